"""MC-Stereo (Feng et al., 3DV 2024): ConvNeXt features, plain correlation volume, multi-peak lookup with a
cascade search range, one update block per cascade stage. `mc+a` = the same network fed (I_L', I_R up),
the paper's mitigation. State-dict names equal the official ones."""
from __future__ import annotations

import torch

from ivf.models.base import Recorder, StereoNetwork
from ivf.models.branches import (
    build_corr_branch,
    build_gru1,
    build_zqr,
    context_states,
    corr_volume,
    full_precision,
    gru1_step,
    initial_peaks,
    stage_index,
)
from ivf.models.configs import MCConfig
from ivf.nn.confidence import support_confidence
from ivf.nn.extractors import ConvNeXtContext
from ivf.nn.lookup import PeakLookup
from ivf.nn.upsampling import convex_upsample
from ivf.prediction import Prediction


class MCStereo(StereoNetwork):
    name = "mc"

    def __init__(self, config: MCConfig):
        super().__init__(config)
        cfg = config
        if cfg.degrade_left:
            self.name = "mc+a"
            self.needs_left_degraded = True
        build_corr_branch(self, cfg, cfg.corr)
        self.cnet = ConvNeXtContext(list(cfg.hidden), cfg.context_backbone, cfg.stride, cfg.context_width)
        build_gru1(self, cfg, cfg.cascade, cfg.cost_c1)
        self.context_zqr_convs = build_zqr(cfg, list(cfg.hidden))

    def _inputs(self, l, ld):
        return ld if self.config.degrade_left else l

    _refiner_left = _inputs  # the refiner matches the left view the correlation branch sees (mc+a: I_L')

    def _volumes(self, l, r, ld):
        return {"cor": corr_volume(self, self.config, self._inputs(l, ld), r)[:, 0]}

    def _forward(self, l, r, ld, *, iters: int, rec: Recorder, trace: bool) -> Prediction:
        cfg = self.config
        left = self._inputs(l, ld)
        vol = corr_volume(self, cfg, left, r)  # B,1,D,h,w
        net, inp = context_states(self.cnet(left), self.context_zqr_convs)
        context = net[0]  # MC feeds the initial 1/s hidden state to every update as context
        lookup = PeakLookup(vol, 2)
        peaks = initial_peaks(vol, cfg.cascade[0].peaks)
        seq = []
        for itr in range(iters):
            g = gru1_step(self, cfg.cascade, itr, net, inp, context, lookup, peaks)
            if self._need_upsample(itr, iters, rec):
                up = convex_upsample(g.disp, g.mask, cfg.stride)
                seq.append(up)
                rec.add(itr + 1, 0, disp_cor=up, peaks=peaks, weights=g.peak_weights,
                        radius=cfg.cascade[stage_index(cfg.cascade, itr)].radius)
            net, peaks = g.net, g.next_peaks
        pred = Prediction(disparity=seq[-1], disp_cor_seq=seq if self.training else seq[-1:])
        if not self.training:
            pred.confidence = support_confidence(vol[:, 0], pred.disparity, cfg.stride)  # B,1,H,W
        if trace:
            with full_precision(l):
                pred.volumes = {"cor": torch.log_softmax(vol[:, 0].float(), 1).detach().cpu()}
        return pred
