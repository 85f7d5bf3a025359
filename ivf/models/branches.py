"""Parts that the networks are composed of, registered on the host module under the official names.

IGEV-Stereo = concatenation branch + RAFT context + GRU2 loop; MC-Stereo = correlation branch + ConvNeXt
context + multi-peak GRU1 loop; IVF-AStereo = both branches, one context trunk, both GRU loops. The
`build_*` functions add submodules to a host (so state-dict names stay those of the official checkpoints)
and the `*_forward` / `*_step` functions run them; no model imports another.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ivf.models.configs import CascadeStage, ConcatConfig, CorrConfig, NetworkConfig
from ivf.nn.blocks import BasicConv, Conv2x, FeatureAtt, Hourglass
from ivf.nn.extractors import ConvNeXtUNet, MobileNetUNet, stem
from ivf.nn.lookup import PeakLookup
from ivf.nn.update import MotionEncoder, MultiLevelUpdate
from ivf.nn.upsampling import context_upsample, convex_upsample
from ivf.nn.volumes import all_pairs_correlation, correlation_volume, groupwise_correlation_volume


@contextmanager
def full_precision(x: torch.Tensor):
    """Volumes, softmax and lookups run in fp32 even under bf16/fp16 autocast."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        yield


def normalize(img: torch.Tensor) -> torch.Tensor:
    """0..255 -> -1..1 as the official IGEV/MC code (no ImageNet statistics)."""
    return (2 * (img / 255.0) - 1.0).contiguous()


# ---------------------------------------------------------------- concatenation branch (IGEV)

@dataclass
class ConcatOutputs:
    match_left: torch.Tensor  # B,C,h,w matching descriptors
    match_right: torch.Tensor
    gev: torch.Tensor  # B,G,D,h,w geometry encoding volume (C_cat)
    init_logits: torch.Tensor  # B,D,h,w classifier output
    left_feat: torch.Tensor  # B,C,h,w U-Net + stem features of the left view (init upsampler, shared corr)
    right_feat: torch.Tensor  # B,C,h,w the same for the right view
    stems_left: list[torch.Tensor]  # [B,c,H/2,W/2, B,c,H/4,W/4, ...]
    extra_feat: torch.Tensor | None = None  # B,C,h,w the same for concat_forward's `extra` view


def build_concat_branch(host: nn.Module, cfg: NetworkConfig, cc: ConcatConfig) -> None:
    s = cfg.stride
    if cc.backbone_scale not in (1, 2) or s // cc.backbone_scale not in (4, 8):
        raise ValueError(f"backbone_scale {cc.backbone_scale} does not fit stride {s}")
    host.feature = MobileNetUNet(cc.backbone, out_stride=s // cc.backbone_scale)
    host.backbone_scale = cc.backbone_scale
    n_stems = cfg.downsample
    if len(cc.stem_ch) < n_stems:
        raise ValueError(f"stem_ch needs {n_stems} entries for stride {s}")
    chans = (3,) + tuple(cc.stem_ch[:n_stems])
    for i in range(n_stems):
        setattr(host, f"stem_{2 ** (i + 1)}", stem(chans[i], chans[i + 1]))
    feat_ch = host.feature.out_channels
    match_ch = feat_ch[0] + chans[-1]
    host.conv = BasicConv(match_ch, match_ch, norm="in", kernel_size=3, stride=1, padding=1)
    host.desc = nn.Conv2d(match_ch, match_ch, 1)
    host.corr_stem = BasicConv(cc.groups, cc.groups, is_3d=True, kernel_size=3, stride=1, padding=1)
    host.corr_feature_att = FeatureAtt(cc.groups, match_ch)
    # hourglass guides at 2s, 4s, 8s: the U-Net's three coarser outputs, or (stride-8 U-Net) its last one pooled
    guides = tuple(feat_ch[1:]) if len(feat_ch) == 4 else (feat_ch[1], feat_ch[2], feat_ch[2])
    host.cost_agg = Hourglass(cc.hourglass_ch, guides, out_ch=cc.groups)
    host.classifier = nn.Conv3d(cc.groups, 1, 3, 1, 1, bias=False)
    host.concat_groups = cc.groups


def _stems(host: nn.Module, img: torch.Tensor, n: int) -> list[torch.Tensor]:
    out, x = [], img
    for i in range(n):
        x = getattr(host, f"stem_{2 ** (i + 1)}")(x)
        out.append(x)
    return out


@dataclass
class ViewFeatures:
    pyramid: list[torch.Tensor]  # U-Net outputs [B,c,h,w, B,c',h/2,w/2, ...] from the 1/s grid down
    stems: list[torch.Tensor]  # [B,c,H/2,W/2, B,c,H/4,W/4, ...]
    match: torch.Tensor  # B,C,h,w matching input cat(U-Net 1/s, last stem)


def image_features(host: nn.Module, cfg: NetworkConfig, views: list[torch.Tensor]) -> list[ViewFeatures]:
    """U-Net pyramid, stems and matching input of each view, run as one batch (the norms are per sample:
    InstanceNorm, and BatchNorm frozen as in training or eval, so batching changes no result)."""
    b = views[0].shape[0]
    img = torch.cat(views) if len(views) > 1 else views[0]  # V*B,3,H,W
    small = F.avg_pool2d(img, host.backbone_scale) if host.backbone_scale > 1 else img
    feats, stems = host.feature(small), _stems(host, img, cfg.downsample)
    match = torch.cat((feats[0], stems[-1]), 1)  # V*B,C,h,w

    def view(t: torch.Tensor, i: int) -> torch.Tensor:
        return t[i * b:(i + 1) * b]

    return [ViewFeatures([view(f, i) for f in feats], [view(x, i) for x in stems], view(match, i))
            for i in range(len(views))]


def concat_forward(host: nn.Module, cfg: NetworkConfig, left: torch.Tensor, right: torch.Tensor,
                   extra: torch.Tensor | None = None) -> ConcatOutputs:
    """left/right normalised B,3,H,W -> group-wise volume regularised by the hourglass, and init logits.
    `extra`: one more view run through the same extractor in the same batch (IVF's I_L' for a shared
    correlation backbone); its matching input is returned as `extra_feat`."""
    views = image_features(host, cfg, [left, right] + ([extra] if extra is not None else []))
    fl, sl, left0, right0 = views[0].pyramid, views[0].stems, views[0].match, views[1].match
    match_left = host.desc(host.conv(left0))  # B,C,h,w
    match_right = host.desc(host.conv(right0))
    with full_precision(left):
        vol = groupwise_correlation_volume(match_left.float(), match_right.float(), cfg.levels, host.concat_groups)
    vol = host.corr_feature_att(host.corr_stem(vol), left0)  # B,G,D,h,w
    guides = fl[1:] if len(fl) == 4 else [fl[1], fl[2], F.avg_pool2d(fl[2], 2)]
    gev = host.cost_agg(vol, guides)  # B,G,D,h,w
    init_logits = host.classifier(gev).squeeze(1)  # B,D,h,w
    return ConcatOutputs(match_left, match_right, gev, init_logits, left0, right0, sl,
                         views[2].match if extra is not None else None)


def build_init_upsampler(host: nn.Module, cfg: NetworkConfig, cc: ConcatConfig, match_ch: int) -> None:
    """IGEV's superpixel upsampler of the initial disparity (stride 4 only; stride 8 upsamples bilinearly)."""
    if cfg.stride != 4:
        return
    host.spx = nn.Sequential(nn.ConvTranspose2d(2 * cc.stem_ch[0], 9, 4, 2, 1))
    host.spx_2 = Conv2x(24, cc.stem_ch[0], deconv=True, norm="in")
    host.spx_4 = nn.Sequential(
        BasicConv(match_ch, 24, norm="in", kernel_size=3, stride=1, padding=1),
        nn.Conv2d(24, 24, 3, 1, 1, bias=False), nn.InstanceNorm2d(24), nn.ReLU())


def upsample_init(host: nn.Module, cfg: NetworkConfig, init_disp: torch.Tensor, co: ConcatOutputs) -> torch.Tensor:
    """init_disp: B,1,h,w (level units) -> B,1,H,W full-resolution pixels."""
    s = cfg.stride
    if s != 4:
        return F.interpolate(init_disp * s, scale_factor=s, mode="bilinear", align_corners=False)
    x = host.spx_2(host.spx_4(co.left_feat), co.stems_left[0])
    weights = torch.softmax(host.spx(x), 1)  # B,9,H,W
    return context_upsample(init_disp * s, weights)


def build_gru2_upsampler(host: nn.Module, cfg: NetworkConfig, cc: ConcatConfig, mask_ch: int) -> None:
    if cfg.stride == 4:
        host.spx_2_gru = Conv2x(mask_ch, cc.stem_ch[0], deconv=True)
        host.spx_gru = nn.Sequential(nn.ConvTranspose2d(2 * cc.stem_ch[0], 9, 4, 2, 1))


def gru2_mask_head(cfg: NetworkConfig) -> tuple[nn.Module, int]:
    """IGEV's 32-channel mask features at stride 4; a convex-upsampling mask (9*s*s) at stride 8."""
    h = cfg.hidden[0]
    if cfg.stride == 4:
        return nn.Sequential(nn.Conv2d(h, 32, 3, padding=1), nn.ReLU(inplace=True)), 32
    return nn.Sequential(nn.Conv2d(h, cfg.mask_hidden, 3, padding=1), nn.ReLU(inplace=True),
                         nn.Conv2d(cfg.mask_hidden, 9 * cfg.stride ** 2, 1)), 9 * cfg.stride ** 2


def upsample_gru2(host: nn.Module, cfg: NetworkConfig, disp: torch.Tensor, mask: torch.Tensor,
                  stems_left: list[torch.Tensor]) -> torch.Tensor:
    """GRU2 disparity B,1,h,w (level units) -> B,1,H,W: IGEV context upsampling or convex at stride 8."""
    if cfg.stride == 4:
        x = host.spx_2_gru(mask, stems_left[0])
        weights = torch.softmax(host.spx_gru(x), 1)  # B,9,H,W
        return context_upsample(disp * 4.0, weights)
    return convex_upsample(disp, 0.25 * mask, cfg.stride)


def build_gru2(host: nn.Module, cfg: NetworkConfig, cost_ch: int) -> None:
    mask, mask_ch = gru2_mask_head(cfg)
    host.update_block = MultiLevelUpdate(
        MotionEncoder(cost_ch, 1, c1=cfg.motion_mid, c2=cfg.motion_mid, d=cfg.motion_mid, out=cfg.motion_ch),
        list(cfg.hidden), head_out=1, mask=mask,
        gru_names=("gru04", "gru08", "gru16"), head_hidden=cfg.head_hidden,
        head_name="disp_head", mask_name="mask_feat_4")
    host.gru2_mask_ch = mask_ch


# ---------------------------------------------------------------- context

def build_zqr(cfg: NetworkConfig, in_ch: list[int]) -> nn.ModuleList:
    return nn.ModuleList([nn.Conv2d(c, 3 * h, 3, padding=1) for c, h in zip(in_ch, cfg.hidden)])


def context_states(heads_out: list[tuple[torch.Tensor, torch.Tensor]], zqr: nn.ModuleList):
    """[(tanh hidden, relu context)] per level -> (hidden list, [[cz, cr, cq]] list), computed once."""
    net = [h for h, _ in heads_out]
    inp = [list(conv(c).split(conv.out_channels // 3, dim=1)) for (_, c), conv in zip(heads_out, zqr)]
    return net, inp


# ---------------------------------------------------------------- correlation branch + GRU1 (MC)

SHARED = "shared"  # CorrConfig.backbone value: reuse the concatenation branch's U-Net (IVF small)


def build_corr_branch(host: nn.Module, cfg: NetworkConfig, rc: CorrConfig, match_ch: int | None = None) -> None:
    """MC's ConvNeXt U-Net (`fnet`), or with backbone "shared" a projection of the concatenation branch's
    U-Net features (the views still differ: the correlation sees I_L', the concatenation I_L)."""
    if rc.backbone == SHARED:
        if match_ch is None:
            raise ValueError("a shared correlation backbone needs the concatenation branch")
        host.fnet = nn.Sequential(BasicConv(match_ch, rc.feat_ch, norm="in", kernel_size=3, stride=1, padding=1),
                                  nn.Conv2d(rc.feat_ch, rc.feat_ch, 1))
    else:
        host.fnet = ConvNeXtUNet(rc.backbone, rc.feat_ch, out_stride=cfg.stride)
    host.corr_shared = rc.backbone == SHARED


def match_correlation(co: ConcatOutputs) -> torch.Tensor:
    """IGEV's all-pairs correlation of the concatenation branch's matching descriptors, fp32: B,W2,h,w."""
    with full_precision(co.match_left):
        return all_pairs_correlation(co.match_left.float(), co.match_right.float())


def corr_volume(host: nn.Module, cfg: NetworkConfig, left: torch.Tensor, right: torch.Tensor,
                co: ConcatOutputs | None = None) -> torch.Tensor:
    """Normalised B,3,H,W views -> B,1,D,h,w plain correlation (fp32). With a shared backbone the features
    come from `co` (computed by the concatenation branch): its `extra_feat` view if it ran one, else `left`
    is the concatenation branch's own left view."""
    if host.corr_shared:
        fl = host.fnet(co.extra_feat if co.extra_feat is not None else co.left_feat)
        fr = host.fnet(co.right_feat)
    else:
        fl, fr = host.fnet(left), host.fnet(right)
    with full_precision(left):
        return correlation_volume(fl.float(), fr.float(), cfg.levels)


def build_gru1(host: nn.Module, cfg: NetworkConfig, cascade: tuple[CascadeStage, ...], cost_c1: int,
               extra_disp_ch: int = 0) -> None:
    """One MC update block per cascade stage (`update_block_0..`), each with its own GRUs and heads."""
    h = cfg.hidden[0]
    for i, st in enumerate(cascade):
        taps = 2 * st.radius + 1
        mask_hidden = cfg.mask_hidden
        mask = nn.Sequential(nn.Conv2d(h, mask_hidden, 3, padding=1), nn.ReLU(inplace=True),
                             nn.Conv2d(mask_hidden, 9 * cfg.stride ** 2, 1))
        enc = MotionEncoder(st.peaks * 2 * taps, st.peaks + extra_disp_ch, c1=cost_c1, c2=cfg.motion_mid,
                            d=cfg.motion_mid, out=cfg.motion_ch)
        block = MultiLevelUpdate(enc, list(cfg.hidden), head_out=st.peaks * taps, mask=mask,
                                 gru_names=("gru08", "gru16", "gru32"), extra_ch=h, head_hidden=cfg.head_hidden,
                                 head_name="local_cost_head", mask_name="mask")
        setattr(host, f"update_block_{i}", block)


def stage_index(cascade: tuple[CascadeStage, ...], itr: int) -> int:
    """Cascade stage of 0-based iteration `itr`."""
    start = 0
    for i, st in enumerate(cascade):
        if st.iters is None or itr < start + st.iters:
            return i
        start += st.iters
    return len(cascade) - 1


# Where a match leaves the image (near the left border) the correlation is zero at every level beyond x, so
# several levels tie exactly and the top-K order is whatever the kernel does. PyTorch's CPU order is what the
# official MC-Stereo computes (the forward fixture holds it), but onnxruntime orders ties differently (25 % of
# the pixels of a 192x256 pair differed, 94 % of them in its leftmost 64 columns). The ONNX export therefore
# sets TIE_BREAK > 0 (ivf.deploy.onnx): a ramp far below any real difference sends ties to the lower level,
# and the graph then equals PyTorch under the same rule. 0 (the default) leaves PyTorch's order.
TIE_BREAK = 0.0


def initial_peaks(cost: torch.Tensor, k: int) -> torch.Tensor:
    """Top-K levels of softmax(cost) per pixel: B,1,D,h,w -> B,K,h,w (integer levels as float); exact ties in
    the kernel's order, or to the lower level when TIE_BREAK > 0."""
    with full_precision(cost):
        prob = torch.softmax(cost[:, 0].float(), dim=1)  # B,D,h,w
        if TIE_BREAK:
            levels = torch.arange(prob.shape[1], device=prob.device, dtype=prob.dtype).view(1, -1, 1, 1)
            prob = prob - TIE_BREAK * levels
        return prob.topk(k, dim=1).indices.float()


@dataclass
class GRU1Out:
    net: list[torch.Tensor]
    cost: torch.Tensor  # B,M,h,w refined local cost C_R (M = K*(2r+1))
    candidates: torch.Tensor  # B,M,h,w candidate disparities (level units)
    disp: torch.Tensor  # B,1,h,w soft-argmax over all candidates
    next_peaks: torch.Tensor  # B,K',h,w
    peak_weights: torch.Tensor  # B,K,h,w softmax mass of each peak's window
    mask: torch.Tensor  # B,9*s*s,h,w convex-upsampling mask (x0.25 applied)


def gru1_step(host: nn.Module, cascade: tuple[CascadeStage, ...], itr: int, net, inp, context: torch.Tensor,
              lookup: PeakLookup, peaks: torch.Tensor, extra_disp: torch.Tensor | None = None) -> GRU1Out:
    """One MC-Stereo iteration: multi-peak lookup, update block of the stage, refined cost, soft-argmax,
    next peaks (top-K' of the refined distribution, K' = the next iteration's stage's peak count)."""
    si = stage_index(cascade, itr)
    st = cascade[si]
    peaks = peaks.detach()
    with full_precision(peaks):
        corr, local_cost, cand = lookup(peaks, st.radius)
    disp_in = peaks if extra_disp is None else torch.cat((peaks, extra_disp), 1)
    block = getattr(host, f"update_block_{si}")
    net, mask, delta = block(net, inp, corr, disp_in, extra=(context,))
    with full_precision(peaks):
        cost = local_cost + delta.float()  # B,M,h,w
        prob = torch.softmax(cost, dim=1)
        disp = (prob * cand).sum(1, keepdim=True)  # B,1,h,w
        k_next = cascade[stage_index(cascade, itr + 1)].peaks
        idx = prob.topk(k_next, dim=1).indices
        next_peaks = cand.gather(1, idx)
        weights = prob.view(prob.shape[0], st.peaks, -1, *prob.shape[-2:]).sum(2)  # B,K,h,w
    return GRU1Out(net, cost, cand, disp, next_peaks, weights, 0.25 * mask)
