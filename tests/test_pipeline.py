"""The per-frame pipeline: reference and fast agree; the refinement lowers Eq. 6; the FlyingThings3D
rescaling round-trips; it runs on the real Snoopy and DeepDeform samples; bad input is named."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import fast.pipeline as fp
import reference.pipeline as rp
from fast.data.frames import open_frames
from fast.checkpoint import save_weights
from fast.flownet3d import FlowNet3D, FlowNet3DConfig
from fast.data.sequences import generate_sequence
from reference.flownet3d_config import read_weights_npz
from tests.conftest import shared_data_path

SMALL = rp.PipelineConfig(volume=24, voxel_size=0.016, baseline_iterations=2, npoints=1024)
STEP = 8  # 80 x 60 pixels


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    return open_frames(generate_sequence(tmp_path_factory.mktemp("arm") / "arm", "arm", "bend", frames=3, seed=3))


def _frame(frames, i):
    depth, K = rp.downsample(frames.masked_depth(i), frames.K, STEP)
    rows, cols = np.nonzero(depth > 0)
    pts = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(len(rows))], 1) * depth[rows, cols, None]
    return depth, K, pts + frames.flow(i)[::STEP, ::STEP][rows, cols]


def _run_both(frames, flow: bool, config=SMALL):
    d0, K, _ = _frame(frames, 0)
    d2, _, targets = _frame(frames, 2)
    ref = rp.Reconstruction(K, *d0.shape, config)
    fas = fp.Reconstruction(K, *d0.shape, config, dtype=torch.float64)
    ref.first_frame(d0)
    fas.first_frame(d0)
    info_r = ref.process_frame(d2, rp.oracle_flow(targets) if flow else None)
    info_f = fas.process_frame(d2, fp.oracle_flow(torch.from_numpy(targets)) if flow else None)
    return ref, fas, info_r, info_f


@pytest.mark.parametrize("flow", [True, False], ids=["oracle-refine", "killing-baseline"])
def test_reference_and_fast_pipelines_agree(arm, flow):
    ref, fas, info_r, info_f = _run_both(arm, flow)
    np.testing.assert_allclose(fas.pose.numpy(), ref.pose, atol=1e-9)
    np.testing.assert_allclose(fas.tsdf.numpy(), ref.tsdf, atol=1e-7)
    np.testing.assert_allclose(fas.weight.numpy(), ref.weight, atol=1e-7)
    for key in ("energy_before", "energy_after", "icp_rmse", "band_voxels", "refine_iterations"):
        np.testing.assert_allclose(info_f[key], info_r[key], rtol=1e-6, err_msg=key)
    if flow:  # the Eq. 6-8 refinement lowers Eq. 6 (the baseline at its default step need not: see README);
        # at alpha 0.1 on voxel distances it oscillates where the band meets unobserved voxels, so by less
        # than the weaker step on the normalised TSDF did (docs/SPECIFICATION.md, section 10)
        assert info_r["energy_after"] < 0.9 * info_r["energy_before"]


@pytest.mark.parametrize("flow", ["oracle", "zero", "killing", "sobolev"])
@pytest.mark.parametrize("volume, max_weight, dtype", [(24, float("inf"), torch.float32),
                                                       (21, 1.5, torch.float64)], ids=["24-f32", "21-capped-f64"])
def test_the_sparse_frames_equal_the_whole_volume_steps_bit_for_bit(arm, flow, volume, max_weight, dtype):
    """Reconstruction(sparse=True) works only on the blocks where something happens (the canonical's
    active blocks, the live integration's boxes, the band); it must give what the step functions on
    whole volumes give (sparse=False): the same TSDF and weight bits, pose and figures, frame after
    frame; also with a volume not a multiple of the block size (partial blocks) and a weight cap."""
    cfg = rp.PipelineConfig(volume=volume, voxel_size=0.016, baseline_iterations=3, max_weight=max_weight,
                            baseline="sobolev" if flow == "sobolev" else "killing")
    d0, K, _ = _frame(arm, 0)
    recs = [fp.Reconstruction(K, *d0.shape, cfg, dtype=dtype, sparse=sparse) for sparse in (True, False)]
    for rec in recs:
        rec.first_frame(d0)
    for i in (1, 2, 1):                                                    # back to frame 1: motion both ways
        depth, _, targets = _frame(arm, i)
        infos = []
        for rec in recs:
            flow_fn = (fp.oracle_flow(torch.from_numpy(targets)) if flow == "oracle" else
                       (lambda live, canonical, pose: torch.zeros_like(live)) if flow == "zero" else None)
            infos.append(rec.process_frame(depth, flow_fn))
        sparse, dense = recs
        assert torch.equal(sparse.tsdf, dense.tsdf) and torch.equal(sparse.weight, dense.weight), f"frame {i}"
        assert torch.equal(sparse.pose, dense.pose)
        assert {k: v for k, v in infos[0].items() if not k.startswith("time_")} == \
               {k: v for k, v in infos[1].items() if not k.startswith("time_")}
        assert infos[0]["band_voxels"] > 20
        from fast.tsdf import active_blocks
        assert torch.equal(sparse._active, active_blocks(sparse.tsdf, sparse.weight, max_weight))  # kept up to date


@pytest.mark.parametrize("flow", ["zero", "killing"])
def test_a_frame_checks_its_inputs_once_at_the_boundary(arm, flow):
    """`process_frame` validates the depth map once (`Reconstruction._depth`); what it makes from it
    (the live cloud, the synthetic depth, the live volume, the band) goes through the unchecked kernels,
    so no depth, volume or integration check runs again inside the frame (sparse path)."""
    import sys

    import fast.camera
    import fast.refine
    import fast.tsdf

    watched = {f.__code__: name for name, f in (
        ("check_depth", fast.camera.check_depth), ("check_volume", fast.tsdf.check_volume),
        ("check_volume_shape", fast.tsdf.check_volume_shape), ("check_intrinsics", fast.camera.check_intrinsics),
        ("integration_inputs", fast.tsdf.integration_inputs), ("band_mask", fast.refine.band_mask))}
    d0, K, _ = _frame(arm, 0)
    d1, _, _ = _frame(arm, 1)
    cfg = rp.PipelineConfig(volume=24, voxel_size=0.016, baseline_iterations=2)
    rec = fp.Reconstruction(K, *d0.shape, cfg, dtype=torch.float32)
    rec.first_frame(d0)
    calls = []

    def profile(frame, event, arg):
        if event == "call" and frame.f_code in watched:
            calls.append(watched[frame.f_code])

    flow_fn = (lambda live, canonical, pose: torch.zeros_like(live)) if flow == "zero" else None
    sys.setprofile(profile)
    try:
        info = rec.process_frame(d1, flow_fn)
    finally:
        sys.setprofile(None)
    assert calls == ["check_depth"], calls
    assert info["band_voxels"] > 20
    with pytest.raises(ValueError, match="depth"):                          # and that one check still refuses
        rec.process_frame(np.full(d1.shape, np.nan), flow_fn)


def test_model_flow_agrees_between_reference_and_fast(tmp_path):
    torch.manual_seed(0)
    small = FlowNet3DConfig(features="xyz", sa_npoints=(256, 128, 32, 8))  # fewer points: quick
    model = FlowNet3D(small).double().eval()
    params, config = read_weights_npz(save_weights(model, tmp_path / "w.npz"))
    with pytest.raises(ValueError, match="xyz"):
        fp.flownet_flow(FlowNet3D(FlowNet3DConfig(features="rgb")), SMALL)
    # jittered clouds: back-projected pixels lie on a grid whose tied distances the two paths' last-bit
    # differences would break differently (FPS and ball query pick by index on exact ties)
    rng = np.random.default_rng(0)
    live = rng.uniform((-0.15, -0.1, 0.75), (0.15, 0.1, 0.85), (700, 3))
    canonical = live + 0.01 * np.sin(live * 20) + rng.normal(0, 1e-3, live.shape)
    cfg = rp.PipelineConfig(npoints=512)
    pose = np.eye(4)
    pose[:3, 3] = (0.01, -0.02, 0.005)
    flow_r = rp.flownet_flow(params, cfg, frame=1, model_config=config)(live, canonical, pose)
    flow_f = fp.flownet_flow(model, cfg, frame=1)(torch.from_numpy(live), torch.from_numpy(canonical),
                                                    torch.from_numpy(pose))
    assert flow_r.shape == live.shape and np.abs(flow_r).max() > 0
    np.testing.assert_allclose(flow_f.numpy(), flow_r, atol=1e-8)


class _ConstantNet(torch.nn.Module):
    """Predicts the same flow `a` (network frame) for every point."""

    def __init__(self, a):
        super().__init__()
        self.a = torch.nn.Parameter(torch.tensor(a, dtype=torch.float64))

    def forward(self, pc1, pc2, feat1=None, feat2=None):
        return self.a.expand_as(pc1)


@given(a=st.tuples(*[st.floats(-1, 1)] * 3), yaw=st.floats(-np.pi, np.pi),
       scale=st.one_of(st.none(), st.tuples(*[st.floats(1, 40)] * 3)))
def test_flyingthings_rescaling_maps_the_network_flow_back(a, yaw, scale):
    """A network that predicts a in its (y up, scaled) frame means the world flow R F S^-1 a."""
    rng = np.random.default_rng(0)
    live_cam = rng.normal(size=(300, 3)) * (0.1, 0.1, 0.02) + (0, 0, 0.8)
    pose = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = (0.1, 0.2, -0.3)
    live = live_cam @ pose[:3, :3].T + pose[:3, 3]
    cfg = rp.PipelineConfig(npoints=64, scale=scale)
    flow = fp.flownet_flow(_ConstantNet(a), cfg)(torch.from_numpy(live), torch.from_numpy(live), torch.from_numpy(pose))
    S = rp.flyingthings_scale(live_cam) if scale is None else np.asarray(scale)
    expected = pose[:3, :3] @ (np.asarray(a) * (1, -1, 1) / S)
    np.testing.assert_allclose(flow.numpy(), np.broadcast_to(expected, live.shape), atol=1e-10)


def test_automatic_scale_gives_the_object_an_8_m_extent():
    pts = np.random.default_rng(1).uniform((-0.15, -0.05, 0.7), (0.15, 0.05, 0.9), (5000, 3))
    s = rp.flyingthings_scale(pts)
    assert s[0] == s[1] == s[2] and abs(s[0] * 0.3 - rp.AUTO_EXTENT) < 0.2
    np.testing.assert_allclose(fp.flyingthings_scale(torch.from_numpy(pts)).numpy(), s)


# --- real data --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, ids, config, step", [
    ("snoopy", "50:51", rp.PipelineConfig(volume=32, voxel_size=0.012, baseline_iterations=3, baseline_step=0.01), 8),
    ("deepdeform_seq017", "300:600", rp.PipelineConfig(volume=24, voxel_size=0.1, baseline_iterations=3,
                                                        baseline_step=0.01, icp_max_distance=0.2), 16),
])
def test_runs_on_real_data_and_the_refinement_energy_falls(name, ids, config, step):
    frames = open_frames(shared_data_path(name), frames=ids)
    d0, K = fp.downsample(torch.from_numpy(frames.masked_depth(frames.ids[0])), torch.from_numpy(frames.K), step)
    d1, _ = fp.downsample(torch.from_numpy(frames.masked_depth(frames.ids[1])), torch.from_numpy(frames.K), step)
    rec = fp.Reconstruction(K.numpy(), *d0.shape, config)
    rec.first_frame(d0)
    info = rec.process_frame(d1)                                   # the KillingFusion baseline
    assert info["icp_fitness"] > 0.5 and np.isfinite(info["icp_rmse"])
    assert info["energy_after"] < info["energy_before"]
    zero = lambda live, can, pose: torch.zeros_like(live)          # noqa: E731 - a flow source: no motion
    info = rec.process_frame(d1, zero)                             # the Eq. 6-8 refinement
    assert info["energy_after"] < info["energy_before"]
    assert bool((rec.weight > 1).any()) and float(rec.tsdf.abs().max()) <= 1


# --- bad input --------------------------------------------------------------------------------------


def test_bad_input_names_the_argument(arm):
    for kwargs, name in (({"volume": 1}, "volume"), ({"baseline": "dynamicfusion"}, "baseline"),
                         ({"scale": (1, -2, 3)}, "scale"), ({"scale": (1, 2)}, "scale"),
                         ({"refine_iterations": -1}, "refine_iterations"), ({"voxel_size": 0}, "voxel_size")):
        with pytest.raises(ValueError, match=name):
            rp.PipelineConfig(**kwargs)
    d0, K, _ = _frame(arm, 0)
    for mod in (rp, fp):
        rec = mod.Reconstruction(K, *d0.shape, SMALL)
        with pytest.raises(ValueError, match="before first_frame"):
            rec.process_frame(d0)
        with pytest.raises(ValueError, match="depth"):
            rec.first_frame(d0[:-1])
        with pytest.raises(ValueError, match="depth"):
            rec.first_frame(np.full(d0.shape, np.nan))
        with pytest.raises(ValueError, match="no valid pixel"):
            rec.first_frame(np.zeros(d0.shape))
    with pytest.raises(ValueError, match="canonical_targets"):
        rp.oracle_flow(np.zeros((3, 3)))(np.zeros((4, 3)), None, None)
