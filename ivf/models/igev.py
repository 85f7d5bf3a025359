"""IGEV-Stereo (Xu et al., CVPR 2023): group-wise volume + 3D hourglass (GEV), combined geometry
lookup with the all-pairs correlation, multi-level ConvGRU. State-dict names equal the official ones."""
from __future__ import annotations

import torch

from ivf.models.base import Recorder, StereoNetwork
from ivf.models.branches import (
    build_concat_branch,
    build_gru2,
    build_gru2_upsampler,
    build_init_upsampler,
    build_zqr,
    concat_forward,
    context_states,
    full_precision,
    match_correlation,
    upsample_gru2,
    upsample_init,
)
from ivf.models.configs import IGEVConfig
from ivf.nn.confidence import support_confidence
from ivf.nn.extractors import MultiBasicEncoder
from ivf.nn.lookup import GeometryLookup
from ivf.nn.upsampling import soft_argmin
from ivf.prediction import Prediction


def correlation_at_levels(corr: torch.Tensor, levels: int) -> torch.Tensor:
    """All-pairs correlation B,W2,h,w read at right x = x - d for d = 0..levels-1 -> B,D,h,w (0 outside)."""
    b, _, h, w = corr.shape
    x = torch.arange(w, device=corr.device).view(1, 1, 1, w)
    d = torch.arange(levels, device=corr.device).view(1, levels, 1, 1)
    idx = (x - d).clamp(min=0).expand(b, levels, h, w)
    return corr.gather(1, idx) * (x - d >= 0)


class IGEVStereo(StereoNetwork):
    name = "igev"

    def __init__(self, config: IGEVConfig):
        super().__init__(config)
        cfg = config
        self.cnet = MultiBasicEncoder(list(cfg.hidden), cfg.context_widths, downsample=cfg.downsample)
        build_concat_branch(self, cfg, cfg.concat)
        match_ch = self.desc.out_channels
        cost_ch = cfg.corr_levels * (2 * cfg.corr_radius + 1) * (cfg.concat.groups + 1)
        build_gru2(self, cfg, cost_ch)
        self.context_zqr_convs = build_zqr(cfg, list(cfg.hidden))
        build_init_upsampler(self, cfg, cfg.concat, match_ch)
        build_gru2_upsampler(self, cfg, cfg.concat, self.gru2_mask_ch)

    def _volumes(self, l, r, ld):
        co = concat_forward(self, self.config, l, r)
        corr = match_correlation(co)  # B,W2,h,w
        return {"cor": correlation_at_levels(corr, self.config.levels), "cat": co.init_logits}

    def _forward(self, l, r, ld, *, iters: int, rec: Recorder, trace: bool) -> Prediction:
        cfg = self.config
        co = concat_forward(self, cfg, l, r)
        init = soft_argmin(co.init_logits)  # B,1,h,w (level units)
        net, inp = context_states(self.cnet(l), self.context_zqr_convs)
        corr = match_correlation(co)  # B,W2,h,w
        with full_precision(l):
            lookup = GeometryLookup(co.gev.float(), corr, cfg.corr_radius, cfg.corr_levels)
        disp = init
        seq = []
        for itr in range(iters):
            disp = disp.detach()
            with full_precision(l):
                feat = lookup(disp)  # B,162,h,w
            net, mask, delta = self.update_block(net, inp, feat, disp)
            disp = disp + delta.float()
            if self._need_upsample(itr, iters, rec):
                up = upsample_gru2(self, cfg, disp, mask, co.stems_left)
                seq.append(up)
                rec.add(itr + 1, 0, disp_cat=up)
        pred = Prediction(disparity=seq[-1], disp_cat_seq=seq if self.training else seq[-1:])
        if self.training:
            pred.disp_init = upsample_init(self, cfg, init, co)
        if not self.training:  # the GEV classifier's support (ivf.nn.confidence: chosen by held-out AUSE)
            pred.confidence = support_confidence(co.init_logits, pred.disparity, cfg.stride)  # B,1,H,W
        if trace:
            with full_precision(l):
                logp_cat = torch.log_softmax(co.init_logits.float(), 1).detach().cpu()
                raw = correlation_at_levels(corr, cfg.levels)  # B,D,h,w
                logp_cor = torch.log_softmax(raw, 1).detach().cpu()
            pred.volumes = {"cor": logp_cor, "cat": logp_cat}
        return pred
