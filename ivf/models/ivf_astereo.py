"""IVF-AStereo (DESIGN §5.2): a correlation volume from (I_L', I_R up) refined by GRU1 (multi-peak cascade,
after MC-Stereo) and a concatenation volume from (I_L, I_R up) refined by GRU2 (after IGEV-Stereo), fused
iteratively: GRU2's disparity feeds GRU1 every iteration; GRU1's refined cost feeds GRU2 in phase 2.

Attribute names follow IGEV (concatenation branch, context encoder, `update_block` = GRU2) and MC
(`fnet`, `update_block_<stage>` = GRU1), so official checkpoints warm-start the matching branches.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from ivf.models.base import Recorder, StereoNetwork
from ivf.models.branches import (
    build_concat_branch,
    build_corr_branch,
    build_gru1,
    build_gru2,
    build_gru2_upsampler,
    build_init_upsampler,
    build_zqr,
    concat_forward,
    context_states,
    corr_volume,
    full_precision,
    gru1_step,
    initial_peaks,
    match_correlation,
    stage_index,
    upsample_gru2,
    upsample_init,
)
from ivf.models.configs import IVFConfig
from ivf.nn.confidence import support_confidence
from ivf.nn.extractors import ContextHeads, MultiBasicEncoder
from ivf.nn.lookup import GeometryLookup, PeakLookup
from ivf.nn.upsampling import convex_upsample, soft_argmin
from ivf.prediction import Prediction


class IVFAStereo(StereoNetwork):
    name = "ivf"
    needs_left_degraded = True

    def __init__(self, config: IVFConfig):
        super().__init__(config)
        cfg = config
        hidden = list(cfg.hidden)
        # context: one trunk on I_L; GRU2 uses `cnet`'s heads, GRU1 its own heads (`cor_heads`)
        self.cnet = MultiBasicEncoder(hidden, cfg.context_widths, downsample=cfg.downsample)
        self.cor_heads = ContextHeads([cfg.context_widths[2]] * len(hidden), hidden)
        build_concat_branch(self, cfg, cfg.concat)
        gev_ch = cfg.gev_levels * (2 * cfg.gev_radius + 1) * (cfg.concat.groups + int(cfg.gru2_corr))
        build_gru2(self, cfg, gev_ch + cfg.message_ch)
        self.context_zqr_convs = build_zqr(cfg, hidden)
        build_init_upsampler(self, cfg, cfg.concat, self.desc.out_channels)
        build_gru2_upsampler(self, cfg, cfg.concat, self.gru2_mask_ch)
        build_corr_branch(self, cfg, cfg.corr, match_ch=self.desc.out_channels)
        build_gru1(self, cfg, cfg.cascade, cfg.cost_c1, extra_disp_ch=1)
        self.cor_context_zqr_convs = build_zqr(cfg, hidden)
        # m_R: GRU1's refined cost and candidate offsets -> message for GRU2, one encoder per cascade stage
        self.message_encoders = nn.ModuleList([
            nn.Sequential(nn.Conv2d(2 * st.peaks * (2 * st.radius + 1), cfg.message_ch, 1), nn.ReLU(inplace=True))
            for st in cfg.cascade])

    # which left view each branch sees (Table 4)
    def _branch_inputs(self, l, ld):
        mode = self.config.input_mode
        cat_left = ld if mode in ("degraded", "swapped") else l
        cor_left = l if mode in ("plain", "swapped") else ld
        return cat_left, cor_left

    def _concat(self, cat_left, cor_left, r):
        """The concatenation branch; with a shared backbone I_L' (when it differs) joins its feature batch."""
        extra = cor_left if self.corr_shared and cor_left is not cat_left else None
        return concat_forward(self, self.config, cat_left, r, extra=extra)

    def _volumes(self, l, r, ld):
        cat_left, cor_left = self._branch_inputs(l, ld)
        co = self._concat(cat_left, cor_left, r)
        return {"cor": corr_volume(self, self.config, cor_left, r, co)[:, 0], "cat": co.init_logits}

    def phase(self, iteration: int) -> int:
        """1 or 2 for a 1-based iteration."""
        return 2 if iteration >= self.config.phase2_start else 1

    def _sends(self, iteration: int) -> tuple[bool, bool]:
        """(GRU1's cost -> GRU2, GRU2's disparity -> GRU1) under fusion scheme 1-5 (Table 6)."""
        f = self.config.fusion
        cost_to_gru2 = f in (2, 4) or (f == 5 and self.phase(iteration) == 2)
        disp_to_gru1 = f in (3, 4, 5)
        return cost_to_gru2, disp_to_gru1

    def _message(self, cost: torch.Tensor | None, candidates: torch.Tensor | None, stage: int,
                 disp_cat: torch.Tensor, send: bool) -> torch.Tensor:
        """GRU1's refined cost C_R^{i-1} (B,M,h,w) on its candidates, encoded relative to D_cat^{i-1} for GRU2."""
        b, _, h, w = disp_cat.shape
        if not send or cost is None:
            return disp_cat.new_zeros(b, self.config.message_ch, h, w)
        offsets = candidates - disp_cat  # B,M,h,w candidates relative to D_cat^{i-1}
        return self.message_encoders[stage](torch.cat((cost, offsets), 1))  # B,msg,h,w

    def _forward(self, l, r, ld, *, iters: int, rec: Recorder, trace: bool) -> Prediction:
        cfg = self.config
        cat_left, cor_left = self._branch_inputs(l, ld)
        co = self._concat(cat_left, cor_left, r)
        init = soft_argmin(co.init_logits)  # B,1,h,w D_cat^0 (level units)
        vol = corr_volume(self, cfg, cor_left, r, co)  # B,1,D,h,w C_cor
        trunk = self.cnet.trunk(l)
        net2, inp2 = context_states(self.cnet.heads(trunk), self.context_zqr_convs)
        net1, inp1 = context_states(self.cor_heads(trunk), self.cor_context_zqr_convs)
        context1 = net1[0]
        corr = match_correlation(co) if cfg.gru2_corr else None  # B,W2,h,w
        with full_precision(l):
            gev_lookup = GeometryLookup(co.gev.float(), corr, cfg.gev_radius, cfg.gev_levels)
        peak_lookup = PeakLookup(vol, 2)
        peaks = initial_peaks(vol, cfg.cascade[0].peaks)
        disp_cat, prev_stage = init, 0
        # C_R^0 = c_ML, the multi-peak local cost at the initial peaks: what GRU2 receives at iteration 1 when the
        # scheme sends GRU1's cost from the start (Table 6's schemes 2 and 4, or phase 2 from iteration 1)
        prev_cost, prev_cand = None, None
        if self._sends(1)[0]:
            with full_precision(l):
                _, prev_cost, prev_cand = peak_lookup(peaks, cfg.cascade[0].radius)  # B,M,h,w each
        seq_cat, seq_cor = [], []
        for itr in range(iters):
            i = itr + 1
            send_cost, send_disp = self._sends(i)
            # GRU2: concatenation-volume lookup around D_cat^{i-1} (+ correlation: gru2_corr) + GRU1's message
            disp_cat = disp_cat.detach()
            with full_precision(l):
                c_l = gev_lookup(disp_cat)  # B,L*(2r+1)*(G+gru2_corr),h,w
            msg = self._message(prev_cost, prev_cand, prev_stage, disp_cat, send_cost)
            net2, mask2, delta = self.update_block(net2, inp2, torch.cat((c_l, msg.to(c_l.dtype)), 1), disp_cat)
            disp_cat = disp_cat + delta.float()  # D_cat^i
            # GRU1: multi-peak lookup around the peaks, sees D_cat^i
            d_in = disp_cat.detach() if send_disp else torch.zeros_like(disp_cat)
            g = gru1_step(self, cfg.cascade, itr, net1, inp1, context1, peak_lookup, peaks, extra_disp=d_in)
            if self._need_upsample(itr, iters, rec):
                up_cat = upsample_gru2(self, cfg, disp_cat, mask2, co.stems_left)
                up_cor = convex_upsample(g.disp, g.mask, cfg.stride)
                seq_cat.append(up_cat)
                seq_cor.append(up_cor)
                st = stage_index(cfg.cascade, itr)
                rec.add(i, self.phase(i), disp_cat=up_cat, disp_cor=up_cor, peaks=peaks, weights=g.peak_weights,
                        radius=cfg.cascade[st].radius)
            prev_cost, prev_cand, prev_stage = g.cost, g.candidates, stage_index(cfg.cascade, itr)
            net1, peaks = g.net, g.next_peaks
        keep = slice(None) if self.training else slice(-1, None)
        pred = Prediction(disparity=seq_cat[-1], disp_cat_seq=seq_cat[keep], disp_cor_seq=seq_cor[keep])
        if self.training:
            pred.disp_init = upsample_init(self, cfg, init, co)
        else:
            pred.confidence = support_confidence(co.init_logits, pred.disparity, cfg.stride)  # B,1,H,W (C_cat)
        if trace:
            with full_precision(l):
                pred.volumes = {"cor": torch.log_softmax(vol[:, 0].float(), 1).detach().cpu(),
                                "cat": torch.log_softmax(co.init_logits.float(), 1).detach().cpu()}
        return pred


GRU2_COST_KEY = "update_block.encoder.convc1.weight"  # the 1x1 conv GRU2's lookup (+ message) enters by


def add_gru2_corr(state_dict: dict[str, torch.Tensor], config: IVFConfig) -> dict[str, torch.Tensor]:
    """Weights of an IVF model without `gru2_corr`, widened for one with it that computes the same function.

    GRU2's lookup per level is [GEV taps G*(2r+1), correlation taps (2r+1)] with gru2_corr and only the GEV taps
    without (ivf.nn.lookup.GeometryLookup), then GRU1's message: the first conv's columns are moved to their new
    places and the correlation taps get zero weights, so a warm start begins exactly where the source stood and
    learns to use the correlation from there. A state dict that already fits (or holds no GRU2) is returned as is.
    """
    w = state_dict.get(GRU2_COST_KEY)  # c1, L*(2r+1)*G + msg, 1, 1
    if not getattr(config, "gru2_corr", False) or w is None:  # (another network's config: nothing to widen)
        return state_dict
    taps, groups, levels = 2 * config.gev_radius + 1, config.concat.groups, config.gev_levels
    if w.shape[1] != levels * taps * groups + config.message_ch:
        return state_dict
    parts = []
    for level in range(levels):
        parts.append(w[:, level * taps * groups:(level + 1) * taps * groups])  # this level's GEV taps
        parts.append(w.new_zeros(w.shape[0], taps, *w.shape[2:]))  # its correlation taps: not used yet
    parts.append(w[:, levels * taps * groups:])  # GRU1's message
    return {**state_dict, GRU2_COST_KEY: torch.cat(parts, 1)}  # c1, L*(2r+1)*(G+1) + msg, 1, 1
