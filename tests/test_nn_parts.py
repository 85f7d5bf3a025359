"""Numerics of the shared network parts against direct loops and hand-made cases."""
import torch
import torch.nn.functional as F

from ivf.nn.lookup import GeometryLookup, PeakLookup, pool_levels, sample_along
from ivf.nn.upsampling import context_upsample, convex_upsample, soft_argmin
from ivf.nn.volumes import all_pairs_correlation, correlation_volume, groupwise_correlation_volume
from ivf.padding import InputPadder


def test_groupwise_volume_matches_loop():
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(2, 8, 3, 7, generator=g), torch.randn(2, 8, 3, 7, generator=g)
    vol = groupwise_correlation_volume(left, right, levels=5, groups=4)
    assert vol.shape == (2, 4, 5, 3, 7)
    for d in range(5):
        for x in range(7):
            for gi in range(4):
                ch = slice(2 * gi, 2 * gi + 2)
                want = (left[:, ch, :, x] * right[:, ch, :, x - d]).mean(1) if x >= d else torch.zeros(2, 3)
                assert torch.allclose(vol[:, gi, d, :, x], want, atol=1e-6)


def test_correlation_volume_is_one_group_and_rejects_bad_groups():
    left, right = torch.randn(1, 6, 2, 5), torch.randn(1, 6, 2, 5)
    vol = correlation_volume(left, right, 3)
    assert vol.shape == (1, 1, 3, 2, 5)
    assert torch.allclose(vol[0, 0, 2, :, 4], (left[0, :, :, 4] * right[0, :, :, 2]).mean(0), atol=1e-6)
    try:
        groupwise_correlation_volume(left, right, 3, groups=4)
    except ValueError as exc:
        assert "groups" in str(exc)
    else:
        raise AssertionError("6 channels in 4 groups must fail")


def test_all_pairs_correlation():
    left, right = torch.randn(1, 4, 2, 5), torch.randn(1, 4, 2, 5)
    corr = all_pairs_correlation(left, right)  # B,W2,h,w
    assert corr.shape == (1, 5, 2, 5)
    assert torch.allclose(corr[0, 1, 0, 3], (left[0, :, 0, 3] * right[0, :, 0, 1]).sum(), atol=1e-5)


def test_sample_along_equals_grid_sample_zeros_align_corners():
    g = torch.Generator().manual_seed(1)
    vol = torch.randn(2, 3, 10, 4, 5, generator=g)  # B,C,L,h,w
    pos = torch.rand(2, 6, 4, 5, generator=g) * 14 - 2  # includes positions outside [0, L-1]
    got = sample_along(vol, pos)
    # reference: grid_sample on (B*h*w, C, 1, L)
    b, c, length, h, w = vol.shape
    v = vol.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, 1, length)
    x = pos.permute(0, 2, 3, 1).reshape(b * h * w, 1, -1, 1)
    grid = torch.cat((2 * x / (length - 1) - 1, torch.zeros_like(x)), -1)
    ref = F.grid_sample(v, grid, align_corners=True, padding_mode="zeros")  # N,C,1,M
    ref = ref.view(b, h, w, c, -1).permute(0, 3, 4, 1, 2)
    assert torch.allclose(got, ref, atol=1e-5)


def test_sample_along_gradient_flows():
    vol = torch.randn(1, 2, 6, 2, 2, requires_grad=True)
    sample_along(vol, torch.full((1, 3, 2, 2), 2.5)).sum().backward()
    assert vol.grad.abs().sum() > 0


def test_peak_lookup_finds_known_peaks_and_candidates():
    d, h, w = 16, 2, 3
    cost = torch.full((1, 1, d, h, w), -5.0)
    cost[0, 0, 3] = 5.0
    cost[0, 0, 11] = 4.0
    lookup = PeakLookup(cost, 2)
    peaks = torch.softmax(cost[:, 0], 1).topk(2, dim=1).indices.float()
    assert peaks[0, :, 0, 0].tolist() == [3.0, 11.0]
    corr, local, cand = lookup(peaks, radius=1)
    assert corr.shape == (1, 2 * 2 * 3, h, w) and local.shape == (1, 6, h, w)
    assert cand[0, :, 0, 0].tolist() == [2, 3, 4, 10, 11, 12]
    assert local[0, 1, 0, 0] == 5.0 and local[0, 4, 0, 0] == 4.0  # window centres hold the peaks
    assert torch.allclose(corr[0, :3, 0, 0], local[0, :3, 0, 0])  # level 0 taps come first per peak


def test_geometry_lookup_channels_and_zero_outside():
    gev = torch.randn(1, 8, 12, 2, 6)
    corr = torch.randn(1, 6, 2, 6)
    lk = GeometryLookup(gev, corr, radius=4, num_levels=2)
    out = lk(torch.full((1, 1, 2, 6), 3.0))
    assert out.shape == (1, 2 * 9 * 9, 2, 6) == (1, lk.channels, 2, 6)
    # GEV level 0 tap k=0 (index 4 of channel 0) sits at disparity 3
    assert torch.allclose(out[0, 4], gev[0, 0, 3])
    # no correlation branch: only GEV taps
    assert GeometryLookup(gev, None, 4, 2).channels == 2 * 9 * 8


def test_pool_levels_halves_length():
    pyr = pool_levels(torch.arange(8.0).view(1, 1, 8, 1, 1), 3)
    assert [p.shape[2] for p in pyr] == [8, 4, 2]
    assert pyr[1].flatten().tolist() == [0.5, 2.5, 4.5, 6.5]


def test_soft_argmin_on_delta():
    logits = torch.full((2, 10, 3, 4), -1e4)
    logits[:, 7] = 1e4
    assert torch.allclose(soft_argmin(logits), torch.full((2, 1, 3, 4), 7.0))


def test_convex_upsample_constant_and_context_upsample():
    disp = torch.full((1, 1, 3, 4), 2.0)
    up = convex_upsample(disp, torch.randn(1, 9 * 16, 3, 4), 4)
    assert up.shape == (1, 1, 12, 16)
    inner = up[..., 4:8, 4:12]  # away from the zero-padded border parents
    assert torch.allclose(inner, torch.full_like(inner, 8.0), atol=1e-5)
    assert (up <= 8.0 + 1e-5).all()
    w = torch.softmax(torch.randn(1, 9, 12, 16), 1)
    up2 = context_upsample(disp * 4, w)[..., 4:8, 4:12]
    assert torch.allclose(up2, torch.full_like(up2, 8.0), atol=1e-5)


def test_padding_round_trip_odd_sizes():
    x = torch.randn(1, 3, 37, 53)
    pad = InputPadder(x.shape, 32)
    (xp,) = pad.pad_tensor(x)
    assert xp.shape[-2:] == (64, 64)
    assert torch.equal(pad.unpad(xp), x)
    assert pad.pad == (5, 6, 13, 14)  # split evenly


def test_convex_upsample_equals_raft_formulation():
    g = torch.Generator().manual_seed(3)
    disp, mask, f = torch.rand(2, 1, 3, 5, generator=g) * 10, torch.randn(2, 9 * 16, 3, 5, generator=g), 4
    # RAFT's reference: mask as B,1,9,f,f,h,w, softmax over the 9 neighbours, 7-D permute
    m = torch.softmax(mask.view(2, 1, 9, f, f, 3, 5), dim=2)
    nb = F.unfold(f * disp, 3, padding=1).view(2, 1, 9, 1, 1, 3, 5)
    ref = (m * nb).sum(2).permute(0, 1, 4, 2, 5, 3).reshape(2, 1, 3 * f, 5 * f)
    assert torch.allclose(convex_upsample(disp, mask, f), ref, atol=1e-5)


def test_depthwise_convolutions_run_fp32_under_cpu_autocast_with_the_same_weights():
    import timm

    from ivf.nn.blocks import CPUDepthwiseConv2d, depthwise_fp32_on_cpu

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(4, 8, 3, padding=1), torch.nn.Conv2d(8, 8, 7, padding=3, groups=8),
                              torch.nn.Conv2d(8, 8, 3, padding=1, groups=8))
    keys = list(net.state_dict())
    assert depthwise_fp32_on_cpu(net) == 1 and list(net.state_dict()) == keys
    assert [type(m) for m in net] == [torch.nn.Conv2d, CPUDepthwiseConv2d, torch.nn.Conv2d]  # 7x7 depthwise only
    net = net[:2]
    x = torch.randn(2, 4, 16, 16, requires_grad=True)
    ref = torch.nn.functional.conv2d(net[0](x), net[1].weight, net[1].bias, padding=3, groups=8)
    torch.testing.assert_close(net(x), ref)  # fp32: unchanged
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(x)
        mid = net[0](x)
    assert mid.dtype == torch.bfloat16 and out.dtype == torch.float32  # the depthwise one in fp32
    out.sum().backward()
    assert net[1].weight.grad is not None and x.grad is not None
    convnext = timm.create_model("convnext_atto", pretrained=False, features_only=True)
    assert depthwise_fp32_on_cpu(convnext) > 0  # timm's depthwise convolutions are found too


def test_networks_are_built_with_fp32_depthwise_convolutions():
    from ivf.models import load
    from ivf.nn.blocks import CPUDepthwiseConv2d

    model = load("ivf", size="small", random_weights=True, settings=("corr.backbone=convnext_atto",))
    assert any(type(m) is CPUDepthwiseConv2d for m in model.modules())


def test_transposed_3d_conv_of_a_height_1_volume_leaves_cpu_autocast():
    # oneDNN's bf16 ConvTranspose3d gives NaN weight gradients for such an input on CPUs with bf16 hardware; in fp32
    # (the guard) the gradient is finite and equals the fp32 one exactly
    from ivf.nn.blocks import BasicConv

    torch.manual_seed(0)
    up = BasicConv(12, 8, deconv=True, is_3d=True, bn=False, kernel_size=4, stride=2, padding=1)
    x = torch.randn(1, 12, 6, 1, 3)  # B,C,D,H,W: the hourglass's coarsest volume of a 64-row crop
    up(x).square().mean().backward()
    ref = up.conv.weight.grad.clone()
    up.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = up(x)
    assert out.dtype == torch.float32
    out.square().mean().backward()
    torch.testing.assert_close(up.conv.weight.grad, ref)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert up(torch.randn(1, 12, 6, 2, 3)).dtype == torch.bfloat16  # larger volumes stay in bf16
