"""FlowNet3D: the torch model (`fast.flownet3d`) against the NumPy reference forward (`reference.flownet3d`).

Everything runs at `FlowNet3DConfig.small()` (clouds of 256 points, npoint 1024 -> 128, 256 -> 64,
64 -> 16, 16 -> 8) with the paper's radii and widths, on random well-spread clouds in a 4 m cube:
uniform points have no near-ties in FPS, ball-query or kNN distances, so both sides select the
same neighbours and the comparison measures the arithmetic alone.
"""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import reference
import reference.flownet3d as rf
from conformance.bad_inputs import naming
from fast.flownet3d import (
    FeaturePropagation, FlowEmbedding, FlowHead, FlowNet3D, FlowNet3DConfig, Grouped, SetAbstraction, SetUpConv,
    SharedMLP,
    bn_momentum_at, flownet3d_forward as fast_forward, load_params,
)
from fast.checkpoint import model_from_weights, save_weights
from reference.flownet3d import check_params, flownet3d_forward, mlp_layers
from reference.flownet3d_config import parameter_shapes, read_weights_npz

N = 256            # points a frame in these tests
VARIANTS = ("xyz", "rgb")


def clouds(seed: int, batch: int = 1, n1: int = N, n2: int = N):
    """A scene-flow-like pair: frame 1 uniform in [-2, 2]^3, frame 2 a moved, independently sampled
    copy (different points, like FlyingThings3D), colours uniform in [0, 1]."""
    rng = np.random.default_rng(seed)
    pc1 = rng.uniform(-2.0, 2.0, (batch, n1, 3))
    pc2 = rng.uniform(-2.0, 2.0, (batch, n2, 3)) + np.array([0.3, -0.1, 0.2])
    return pc1, pc2, rng.uniform(0.0, 1.0, (batch, n1, 3)), rng.uniform(0.0, 1.0, (batch, n2, 3))


def randomise(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Random biases and non-trivial BatchNorm: gamma, beta, running mean and variance drawn at
    random (the defaults 1, 0, 0, 1 would hide a swapped or missing term); float64, eval mode."""
    torch.manual_seed(seed)
    model = model.double()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Linear):
                torch.nn.init.xavier_uniform_(m.weight)
                m.bias.normal_(0.0, 0.1)
            elif isinstance(m, torch.nn.BatchNorm1d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.2)
                m.running_mean.normal_(0.0, 0.3)
                m.running_var.uniform_(0.3, 2.0)
    return model.eval()


def random_model(features: str, seed: int = 0, dtype=torch.float64, **overrides) -> FlowNet3D:
    """A small FlowNet3D, `randomise`d (in float64 whatever ``dtype``, then cast)."""
    return randomise(FlowNet3D(FlowNet3DConfig.small(features, **overrides)), seed).to(dtype)


def run(model: FlowNet3D, pc1, pc2, f1=None, f2=None) -> np.ndarray:
    t = lambda a: None if a is None else torch.as_tensor(a, dtype=next(model.parameters()).dtype)
    with torch.no_grad():
        return model(t(pc1), t(pc2), t(f1), t(f2)).numpy()


def numpy_params(model: FlowNet3D) -> dict:
    return {k: v.detach().cpu().numpy() for k, v in model.state_dict().items() if k != "_extra_state"}


def inputs(features: str, seed: int, batch: int = 1):
    pc1, pc2, f1, f2 = clouds(seed, batch)
    return (pc1, pc2, f1, f2) if features == "rgb" else (pc1, pc2, None, None)


# --- the reference and the torch model compute the same network --------------------------------

@pytest.mark.parametrize("features", VARIANTS)
@pytest.mark.parametrize("config", ["paper", "small"])
def test_state_dict_names_and_shapes_are_the_reference_table(features, config):
    cfg = FlowNet3DConfig(features=features) if config == "paper" else FlowNet3DConfig.small(features)
    state = FlowNet3D(cfg).state_dict()
    assert state.pop("_extra_state") == {"config": cfg.to_dict()}   # the configuration travels with the weights
    want = parameter_shapes(cfg)
    assert sorted(state) == sorted(want)
    assert {k: tuple(v.shape) for k, v in state.items()} == want
    first = 6 if features == "rgb" else 3                      # [x_j - x_i, colour_j] or [x_j - x_i]
    assert want["sa1.mlp.0.conv.weight"] == (32, first)
    assert want["up1.mlp2.0.conv.weight"] == (256, 512 + 3 + 256)   # [max_j [f_j, dx], skip]


@pytest.mark.parametrize("features", VARIANTS)
def test_reference_forward_equals_fast_forward_float64(features):
    model = random_model(features, seed=1)
    params = numpy_params(model)
    pc1, pc2, f1, f2 = inputs(features, seed=2, batch=2)
    got = run(model, pc1, pc2, f1, f2)                                          # (2, N, 3)
    assert got.shape == (2, N, 3)
    for b in range(2):
        want = flownet3d_forward(params, pc1[b], pc2[b], None if f1 is None else f1[b],
                                 None if f2 is None else f2[b], model.config)
        assert want.shape == (N, 3) and want.dtype == np.float64
        assert np.std(want) > 1e-2                               # a flow field, not a constant
        rel = np.abs(got[b] - want).max() / np.abs(want).max()
        assert rel <= 1e-6, f"sample {b}: relative error {rel:.3e}"


@pytest.mark.parametrize("unit", [0.1, 3.0])
def test_length_unit_is_a_change_of_units(unit):
    """``length_unit`` u: the net at u on X equals u times the net at 1 on X / u with radii / u (the
    same weights), in the reference and the fast model alike; u = 1 is FlowNet3D's."""
    model = random_model("xyz", seed=3, length_unit=unit)
    params = numpy_params(model)
    pc1, pc2, _, _ = inputs("xyz", seed=4)
    got = run(model, pc1, pc2)[0]
    plain = dataclasses.replace(model.config, length_unit=1.0,
                                sa_radii=tuple(r / unit for r in model.config.sa_radii))
    want = unit * flownet3d_forward(params, pc1[0] / unit, pc2[0] / unit, config=plain)
    ref = flownet3d_forward(params, pc1[0], pc2[0], config=model.config)
    assert np.abs(ref - want).max() <= 1e-9 * np.abs(want).max()
    assert np.abs(got - ref).max() <= 1e-6 * np.abs(ref).max()
    assert np.abs(ref - unit * flownet3d_forward(params, pc1[0], pc2[0], config=plain)).max() > 1e-3 * np.abs(ref).max()


def test_reference_infers_the_variant_from_the_call():
    """config=None means the paper's network, the `rgb` variant when colours are passed: weights of
    the `xyz` variant then do not fit, and the error lists the layers that differ."""
    params = numpy_params(random_model("xyz"))
    pc1, pc2, f1, f2 = inputs("rgb", seed=3)
    with pytest.raises(ValueError, match="rgb variant") as info:
        flownet3d_forward(params, pc1[0], pc2[0], f1[0], f2[0])
    assert "sa1.mlp.0.conv.weight: (32, 3) (want (32, 6))" in str(info.value)
    assert "fp.mlp.0.conv.weight: (256, 256) (want (256, 259))" in str(info.value)


# One layer at a time: (name, fast module, reference call, inputs) from one table, so a break in the
# whole-network comparison above points at its layer. Sizes are small and odd on purpose.
EPS = 1e-3


def _layer_cases():
    def sa(c_in):
        mod = SetAbstraction(24, 0.9, 6, c_in, (8, 16), EPS, 0.1)
        ref = lambda p, xyz, f: rf.set_abstraction(xyz, f, 24, 0.9, 6, mlp_layers(p, "mlp"), EPS)[1]
        return mod, ref, lambda rng: (rng.uniform(-1, 1, (60, 3)), rng.normal(size=(60, c_in)) if c_in else None)

    def embedding():
        mod = FlowEmbedding(7, 5, (8, 8), EPS, 0.1)
        ref = lambda p, *a: rf.flow_embedding(*a, 7, mlp_layers(p, "mlp"), EPS)
        return mod, ref, lambda rng: (rng.uniform(-1, 1, (20, 3)), rng.uniform(-1, 1, (30, 3)),
                                      rng.normal(size=(20, 5)), rng.normal(size=(30, 5)))

    def upconv(mlp):
        mod = SetUpConv(4, 6, 5, mlp, (8,), EPS, 0.1)
        ref = lambda p, *a: rf.set_upconv(*a, 4, mlp_layers(p, "mlp"), mlp_layers(p, "mlp2"), EPS)
        return mod, ref, lambda rng: (rng.uniform(-1, 1, (25, 3)), rng.uniform(-1, 1, (9, 3)),
                                      rng.normal(size=(25, 5)), rng.normal(size=(9, 6)))

    def fp(c_skip):
        mod = FeaturePropagation(6 + c_skip, (8, 4), EPS, 0.1)
        ref = lambda p, *a: rf.feature_propagation(*a, mlp_layers(p, "mlp"), EPS)
        return mod, ref, lambda rng: (rng.uniform(-1, 1, (25, 3)), rng.uniform(-1, 1, (9, 3)),
                                      rng.normal(size=(25, c_skip)) if c_skip else None, rng.normal(size=(9, 6)))

    def head():
        mod = FlowHead(6, (8,), EPS, 0.1)
        ref = lambda p, x: rf.flow_head(x, mlp_layers(p, "mlp"), p["conv.weight"], p["conv.bias"], EPS)
        return mod, ref, lambda rng: (rng.normal(size=(15, 6)),)

    return {"set_abstraction": sa(4), "set_abstraction_xyz_only": sa(0), "flow_embedding": embedding(),
            "set_upconv": upconv((8,)), "set_upconv_no_mlp": upconv(()), "feature_propagation": fp(5),
            "feature_propagation_no_skip": fp(0), "flow_head": head()}


@pytest.mark.parametrize("name", list(_layer_cases()))
@settings(max_examples=8)
@given(seed=st.integers(0, 2**32 - 1))
def test_each_layer_matches_its_reference_function(name, seed):
    module, ref, make = _layer_cases()[name]
    module = randomise(module, seed % 2**31)
    args = make(np.random.default_rng(seed))
    with torch.no_grad():
        got = module(*(None if a is None else torch.from_numpy(a).unsqueeze(0) for a in args))
    got = (got[1] if isinstance(got, tuple) else got)[0].numpy()                 # (M, C) of sample 0
    want = ref({k: v.numpy() for k, v in module.state_dict().items()}, *args)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


@pytest.mark.parametrize("features", VARIANTS)
def test_fast_functional_forward_matches_the_module(features):
    model = random_model(features, seed=4)
    pc1, pc2, f1, f2 = inputs(features, seed=5)
    want = run(model, pc1, pc2, f1, f2)
    got = fast_forward(numpy_params(model), *(None if a is None else torch.from_numpy(a) for a in (pc1, pc2, f1, f2)),
                       config=model.config)
    np.testing.assert_array_equal(got.numpy(), want)


def test_float32_model_is_close_to_float64():
    model64 = random_model("rgb", seed=6)
    model32 = random_model("rgb", seed=6, dtype=torch.float32)
    pc1, pc2, f1, f2 = inputs("rgb", seed=7)
    want, got = run(model64, pc1, pc2, f1, f2), run(model32, pc1, pc2, f1, f2)
    assert got.dtype == np.float32
    assert np.abs(got - want).max() / np.abs(want).max() < 1e-4


def test_the_paper_network_runs_at_its_smallest_input():
    """The default configuration end to end, at 1024 points a frame (sa1 keeps all of them)."""
    torch.manual_seed(27)
    model = FlowNet3D().eval()                                                   # paper config, rgb
    pc1, pc2, f1, f2 = (torch.tensor(a, dtype=torch.float32) for a in clouds(28, n1=1024, n2=1100))
    with torch.no_grad():
        flow = model(pc1 * 3, pc2 * 3, f1, f2)
    assert flow.shape == (1, 1024, 3) and bool(torch.isfinite(flow).all())


# --- behaviour that can be asserted exactly -----------------------------------------------------

def test_a_batch_is_its_samples_run_one_by_one():
    model = random_model("rgb", seed=8)
    pc1, pc2, f1, f2 = inputs("rgb", seed=9, batch=3)
    together = run(model, pc1, pc2, f1, f2)
    for b in range(3):
        alone = run(model, pc1[b], pc2[b], f1[b], f2[b])                       # unbatched (N, 3) in and out
        assert alone.shape == (N, 3)
        np.testing.assert_allclose(together[b], alone, rtol=0, atol=1e-12)


def test_frames_may_hold_different_numbers_of_points():
    model = random_model("rgb", seed=10)
    pc1, pc2, f1, f2 = clouds(11, batch=1, n1=200, n2=300)
    got = run(model, pc1, pc2, f1, f2)
    assert got.shape == (1, 200, 3)
    want = flownet3d_forward(numpy_params(model), pc1[0], pc2[0], f1[0], f2[0], model.config)
    assert np.abs(got[0] - want).max() / np.abs(want).max() <= 1e-6


@settings(max_examples=5)
@given(shift=st.tuples(*[st.floats(-20.0, 20.0) for _ in range(3)]), seed=st.integers(0, 2**16))
def test_flow_is_invariant_to_translating_both_frames(shift, seed):
    """Every layer sees coordinates only as differences (x_j - x_i) or distances, so moving both
    clouds by the same vector leaves the flow unchanged (FPS, ball query and kNN are too)."""
    model = random_model("xyz", seed=12)
    pc1, pc2, _, _ = clouds(seed)
    t = np.array(shift)
    np.testing.assert_allclose(run(model, pc1 + t, pc2 + t), run(model, pc1, pc2), rtol=0, atol=1e-9)


def _balls_never_overflow(pc: np.ndarray, radius: float, nsample: int) -> bool:
    d = np.linalg.norm(pc[:, None, :] - pc[None, :, :], axis=-1)
    return bool(((d < radius).sum(axis=1) <= nsample).all())


def test_permutations_that_keep_index_0_permute_the_flow():
    """FPS starts at index 0 and then depends on geometry alone, so a permutation that keeps the
    first point selects the same centres in the same order; when no sa1 ball holds more than
    `nsample` points the ball query takes the whole ball, whatever the order. Then the flow of a
    permuted frame 1 is the permuted flow, and permuting frame 2 changes nothing. Moving index 0
    changes the FPS start and so, in general, the flow (FlowNet3D averages over re-orderings for
    that reason)."""
    model = random_model("rgb", seed=13)
    pc1, pc2, f1, f2 = (a[0] for a in clouds(14))
    cfg = model.config
    assert _balls_never_overflow(pc1, cfg.sa_radii[0], cfg.sa_nsamples[0])     # the premise, checked
    assert _balls_never_overflow(pc2, cfg.sa_radii[0], cfg.sa_nsamples[0])
    base = run(model, pc1, pc2, f1, f2)
    rng = np.random.default_rng(15)
    perm = np.concatenate([[0], 1 + rng.permutation(N - 1)])
    np.testing.assert_allclose(run(model, pc1[perm], pc2, f1[perm], f2), base[perm], rtol=0, atol=1e-12)
    np.testing.assert_allclose(run(model, pc1, pc2[perm], f1, f2[perm]), base, rtol=0, atol=1e-12)
    moved = rng.permutation(N)
    moved = moved if moved[0] != 0 else np.roll(moved, 1)
    assert np.abs(run(model, pc1[moved], pc2, f1[moved], f2) - base[moved]).max() > 1e-6


# --- training -----------------------------------------------------------------------------------

@pytest.mark.parametrize("features", VARIANTS)
def test_every_parameter_gets_a_gradient_in_train_mode(features):
    torch.manual_seed(16)
    model = FlowNet3D(FlowNet3DConfig.small(features)).train()              # float32, batch statistics
    pc1, pc2, f1, f2 = (None if a is None else torch.tensor(a, dtype=torch.float32)
                        for a in inputs(features, seed=17, batch=2))
    flow = model(pc1, pc2, f1, f2)
    (flow * torch.randn_like(flow)).sum().backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not dead, f"no gradient reaches {dead}"
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters())
    tracked = [m.num_batches_tracked.item() for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert min(tracked) >= 1                                                 # running statistics updated
    assert model.sa1.mlp[0].bn.num_batches_tracked.item() == 2               # sa1 runs once per frame


def test_initialisation_is_glorot_uniform_with_zero_bias():
    model = FlowNet3D(FlowNet3DConfig.small("rgb"))
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.Linear):
            fan_out, fan_in = m.weight.shape
            bound = (6.0 / (fan_in + fan_out)) ** 0.5
            assert m.weight.abs().max() <= bound, name
            assert torch.count_nonzero(m.bias) == 0, name
    w = model.sa4.mlp[1].conv.weight                                            # 256 x 256: var 2 / 512
    assert abs(w.var().item() / (2.0 / 512) - 1.0) < 0.05


def test_bn_momentum_schedule_is_flownet3d_s():
    assert bn_momentum_at(0) == 0.5 and bn_momentum_at(199_999) == 0.5
    assert bn_momentum_at(200_000) == 0.25 and bn_momentum_at(1_000_000) == 0.5 * 0.5**5
    assert bn_momentum_at(10**8) == 0.01                                        # TF's bn_decay clip 0.99
    model = FlowNet3D(FlowNet3DConfig.small("xyz"))
    model.set_bn_momentum(0.25)
    assert {m.momentum for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)} == {0.25}
    with pytest.raises(ValueError, match=naming("samples_seen")):
        bn_momentum_at(-1)


# --- weights files ------------------------------------------------------------------------------

@pytest.mark.filterwarnings("ignore:.*does not say at what density:UserWarning")  # stand-in weights carry none
def test_npz_round_trip_for_fast_and_reference(tmp_path):
    model = random_model("rgb", seed=18)
    path = save_weights(model, tmp_path / "flownet3d.npz")
    pc1, pc2, f1, f2 = (a[0] for a in inputs("rgb", seed=19))
    loaded = model_from_weights(path).double().eval()
    assert loaded.config == model.config
    np.testing.assert_array_equal(run(loaded, pc1, pc2, f1, f2), run(model, pc1, pc2, f1, f2))
    params, config = read_weights_npz(path)                                     # NumPy alone
    assert config == model.config
    want = run(model, pc1, pc2, f1, f2)
    got = flownet3d_forward(params, pc1, pc2, f1, f2, config)
    assert np.abs(got - want).max() / np.abs(want).max() <= 1e-6


def test_bad_weights_files_name_the_file(tmp_path):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip archive")
    for load in (model_from_weights, read_weights_npz):
        with pytest.raises(ValueError, match="corrupt.npz"):
            load(corrupt)
    plain = tmp_path / "plain.npz"
    np.savez(plain, w=np.zeros(3))
    with pytest.raises(ValueError, match="plain.npz.*__config__"):
        model_from_weights(plain)


@pytest.mark.parametrize("side", ["fast", "reference"])
def test_mismatched_params_are_listed_not_skipped(side):
    """Missing, unexpected and misshapen entries all appear in one error (no strict=False surprises)."""
    model = random_model("rgb", seed=20)
    params = numpy_params(model)
    del params["sa2.mlp.1.bn.running_var"]
    params["sa9.mlp.0.conv.weight"] = np.zeros((2, 2))
    params["up2.mlp2.0.conv.bias"] = np.zeros(7)
    params.pop("fp.mlp.0.bn.num_batches_tracked")                                 # a counter: optional
    check = (lambda p: load_params(FlowNet3D(model.config), p)) if side == "fast" else (
        lambda p: check_params(p, model.config))
    with pytest.raises(ValueError) as info:
        check(params)
    msg = str(info.value)
    assert "missing ['sa2.mlp.1.bn.running_var']" in msg
    assert "unexpected ['sa9.mlp.0.conv.weight']" in msg
    assert "up2.mlp2.0.conv.bias: (7,) (want (256,))" in msg
    assert "num_batches_tracked" not in msg


def test_non_finite_params_are_rejected():
    model = random_model("xyz", seed=21)
    params = numpy_params(model)
    params["head.conv.bias"] = np.array([0.0, np.nan, 0.0])
    pc1, pc2, _, _ = (a[0] for a in inputs("rgb", seed=22))
    with pytest.raises(ValueError, match="head.conv.bias"):
        flownet3d_forward(params, pc1, pc2, config=model.config)
    with pytest.raises(ValueError, match="head.conv.bias"):
        load_params(FlowNet3D(model.config), params)


# --- configuration ------------------------------------------------------------------------------

def test_config_defaults_are_the_papers_and_round_trip():
    c = FlowNet3DConfig()
    assert (c.features, c.sa_npoints, c.sa_radii, c.sa_nsamples) == ("rgb", (1024, 256, 64, 16),
                                                                     (0.5, 1.0, 2.0, 4.0), (16, 16, 8, 8))
    assert c.sa_mlps == ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
    assert (c.embedding_k, c.embedding_mlp, c.upconv_k) == (64, (128, 128, 128), 8)
    assert c.upconv_mlps == ((), (128, 128, 256), (128, 128, 256)) and c.upconv_mlp2s == ((256, 256), (256,), (256,))
    assert (c.fp_mlp, c.head_mlp, c.bn_eps, c.length_unit) == ((256, 256), (128,), 1e-3, 1.0)
    small = FlowNet3DConfig.small("xyz")
    assert FlowNet3DConfig.from_dict(small.to_dict()) == small
    assert FlowNet3DConfig.from_json(small.to_json()) == small
    assert sum(p.numel() for p in FlowNet3D(c).parameters()) == sum(
        int(np.prod(s)) for k, s in parameter_shapes(c).items()
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))


@pytest.mark.parametrize("change, field", [
    (dict(features="depth"), "features"), (dict(sa_npoints=(128, 64, 16)), "sa_npoints"),
    (dict(sa_npoints=(64, 128, 16, 8)), "sa_npoints"), (dict(sa_radii=(0.5, -1.0, 2.0, 4.0)), "sa_radii"),
    (dict(sa_nsamples=(16, 0, 8, 8)), "sa_nsamples"), (dict(embedding_k=65), "embedding_k"),
    (dict(upconv_k=9), "upconv_k"), (dict(sa_mlps=((32,), (64,), (), (256,))), "sa_mlps[2]"),
    (dict(fp_mlp=()), "fp_mlp"), (dict(bn_eps=0.0), "bn_eps"), (dict(bn_momentum=1.5), "bn_momentum"),
    (dict(length_unit=0.0), "length_unit"), (dict(length_unit=float("inf")), "length_unit"),
    (dict(sa_npoints=(2, 2, 2, 2), embedding_k=1, upconv_k=1), "sa_npoints"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=naming(field)):
        dataclasses.replace(FlowNet3DConfig.small(), **change)


def test_config_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown keys.*radius"):
        FlowNet3DConfig.from_dict({**FlowNet3DConfig().to_dict(), "radius": 1.0})


# --- bad input ----------------------------------------------------------------------------------

def _bad_calls():
    """(variant, (pc1, pc2, feat1, feat2), what fast says, what the reference says on sample 0 or
    None for torch-only cases: the reference takes one float64 NumPy sample)."""
    pc1, pc2, f1, f2 = (torch.from_numpy(a) for a in clouds(23, batch=2))
    nan = pc1.clone()
    nan[0, 5, 2] = float("nan")
    return [
        ("rgb", (nan, pc2, f1, f2), "pc1 has a non-finite", "pc1 has a non-finite"),
        ("rgb", (pc1, pc2[..., :2], f1, f2), "pc2 must have shape", "pc2 must have shape"),
        ("rgb", (pc1, pc2[:1], f1, f2[:1]), "pc2 has batch size 1", None),
        ("rgb", (pc1, pc2[0], f1, f2[0]), "must both be batched", None),
        ("rgb", (pc1, pc2, None, f2), "feat1 is required", "feat1 is required"),
        ("rgb", (pc1, pc2, f1, f2[:, :100]), "feat2 must have shape", "feat2 has 100 rows"),
        ("rgb", (pc1, pc2, f1[..., :1], f2), "feat1 must have shape", "feat1 must have shape"),
        ("rgb", (pc1, pc2, f1.float(), f2), "feat1 has dtype torch.float32", None),
        ("rgb", (pc1[:, :100], pc2, f1[:, :100], f2), "pc1 has 100 points.*at least 128", "pc1 must be >= 128"),
        ("rgb", (pc1, pc2[:, :0], f1, f2[:, :0]), "pc2 is empty", "pc2 is empty"),
        ("rgb", (pc1.long(), pc2, f1, f2), "pc1 must be a floating-point", "pc1 must be a floating-point"),
        ("xyz", (pc1, pc2, f1, None), "feat1 given.*'xyz' variant", "feat1 given.*'xyz' variant"),
    ]


@pytest.mark.parametrize("case", range(len(_bad_calls())))
def test_bad_input_raises_naming_the_argument(case):
    features, args, match, ref_match = _bad_calls()[case]
    model = random_model(features, seed=24)
    with pytest.raises(ValueError, match=match):
        model(*args)
    if ref_match is not None:
        sample = [None if a is None else (a[0] if a.dim() == 3 else a).numpy() for a in args]
        with pytest.raises(ValueError, match=ref_match):
            flownet3d_forward(numpy_params(model), *sample, config=model.config)


def test_reference_module_exports():
    """`reference.<name>` is the network's own function of that name (the lazy loader hands out the right
    object, not just something callable), and is listed in `reference.__all__`."""
    import reference.flownet3d_config as rc

    for module, names in ((rf, ("flownet3d_forward", "set_abstraction", "flow_embedding", "set_upconv",
                                "feature_propagation", "shared_mlp", "batch_norm", "flow_head", "conv1x1")),
                          (rc, ("FlowNet3DConfig", "parameter_shapes"))):
        for name in names:
            got = getattr(reference, name)
            assert got is getattr(module, name), f"reference.{name} is {got!r}, not {module.__name__}.{name}"
            assert got.__name__ == name and got.__module__ == module.__name__ and name in reference.__all__


def test_frames_share_the_neighbour_search_but_not_batchnorm_statistics():
    """Two frames of one size go through sa1 stacked (one FPS for both); in training each frame
    still normalises with its own batch statistics and updates the running ones in turn, exactly
    as two separate calls (TF FlowNet3D's weight-shared sa layers)."""
    torch.manual_seed(25)
    stacked = FlowNet3D(FlowNet3DConfig.small("rgb")).double().train()
    separate = copy.deepcopy(stacked)
    pc1, pc2, f1, f2 = (torch.from_numpy(a) for a in clouds(26, batch=2))
    f2 = f2 * 3.0 + 1.0                                        # frame 2's statistics differ from frame 1's
    _, got = stacked.sa1(torch.cat([pc1, pc2]), torch.cat([f1, f2]), frames=2)
    want = torch.cat([separate.sa1(pc1, f1)[1], separate.sa1(pc2, f2)[1]])
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    for a, b in zip(stacked.sa1.buffers(), separate.sa1.buffers()):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    _, pooled = stacked.sa1(torch.cat([pc1, pc2]), torch.cat([f1, f2]))  # one group: mixed statistics
    assert (pooled - want).abs().max() > 1e-3


# --- the pooled last layer (`SharedMLP.forward_pool`) is the plain MLP then max-pool -------------

def _plain_pool(mlp, pieces):
    """The definition: gather, broadcast and concatenate the pieces, then every layer as
    ``relu(BN(Linear))`` on the ``(B M K, C)`` rows, then ``amax`` over the K neighbours."""
    full = [reference_gather(p.feats, p.idx) if isinstance(p, Grouped) else p for p in pieces]
    lead = torch.broadcast_shapes(*(f.shape[:-1] for f in full))
    y = torch.cat([f.expand(*lead, f.shape[-1]) for f in full], dim=-1)
    x = y.reshape(-1, y.shape[-1])
    for layer in mlp:
        x = torch.relu(layer.bn(layer.conv(x)))
    return x.reshape(*lead, -1).amax(dim=2)


def reference_gather(feats, idx):
    return torch.stack([f[i] for f, i in zip(feats, idx)])


@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("groups", [1, 2])
def test_pooling_before_the_last_batchnorm_keeps_values_and_gradients(mode, groups):
    """`forward_pool` takes the max over K before the last BatchNorm + ReLU (with min where the BN
    scale gamma / sigma is negative); in training the batch statistics still pool all M K rows.
    Same outputs, gradients of every parameter and input, and running statistics as the plain
    concatenate / BN / ReLU / amax, in float64, with negative gammas and with repeated neighbours
    (the ball query's padding: exact ties within K)."""
    torch.manual_seed(30)
    b, n, m, k, c = 2 * groups, 13, 7, 5, 4
    fast_mlp = SharedMLP(c + c + 3, (6, 5, 8), EPS, 0.1).double()
    with torch.no_grad():
        for layer in fast_mlp:
            layer.conv.bias.normal_(0.0, 0.3)
            layer.bn.weight.uniform_(0.5, 1.5).mul_(torch.tensor([1.0, -1.0]).repeat(8)[:layer.bn.weight.numel()])
            layer.bn.bias.normal_(0.0, 0.3)
            layer.bn.running_mean.normal_(0.0, 0.3)
            layer.bn.running_var.uniform_(0.3, 2.0)
    plain_mlp = copy.deepcopy(fast_mlp)
    assert (fast_mlp[-1].bn.weight < 0).any() and (fast_mlp[-1].bn.weight > 0).any()
    fast_mlp.train(mode == "train")
    plain_mlp.train(mode == "train")
    feats = torch.randn(b, n, c, dtype=torch.float64, requires_grad=True)
    centre = torch.randn(b, m, 1, c, dtype=torch.float64, requires_grad=True)
    dx = torch.randn(b, m, k, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, n, (b, m, k))
    idx[:, :, 3:] = idx[:, :, :1]                                   # padding: repeated neighbours
    pieces = [Grouped(feats, idx), centre, dx]
    if groups == 1:
        got = fast_mlp.forward_pool(pieces)
        want = _plain_pool(plain_mlp, pieces)
    else:                                                           # frames: statistics per group
        got = fast_mlp.forward_pool(pieces, groups=2)
        halves = [[Grouped(feats[s], idx[s]), centre[s], dx[s]] for s in (slice(0, 2), slice(2, 4))]
        want = torch.cat([_plain_pool(plain_mlp, h) for h in halves])
    assert got.shape == (b, m, 8)
    assert (want == 0).any() and (want > 0).any()                   # ReLU active and inactive
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    weights = torch.randn_like(want)
    inputs = [feats, centre, dx]
    g_fast = torch.autograd.grad((got * weights).sum(), inputs + list(fast_mlp.parameters()))
    g_plain = torch.autograd.grad((want * weights).sum(), inputs + list(plain_mlp.parameters()))
    names = ["feats", "centre", "dx"] + [name for name, _ in fast_mlp.named_parameters()]
    for name, a, e in zip(names, g_fast, g_plain):
        torch.testing.assert_close(a, e, rtol=1e-9, atol=1e-10, msg=lambda s, name=name: f"{name}: {s}")
    for (name, a), e in zip(fast_mlp.named_buffers(), plain_mlp.buffers()):
        torch.testing.assert_close(a, e, rtol=1e-12, atol=1e-12, msg=lambda s, name=name: f"{name}: {s}")
    with torch.no_grad():                                           # the no-gradient path (amax only)
        torch.testing.assert_close(fast_mlp.eval().forward_pool(pieces), _plain_pool(plain_mlp.eval(), pieces),
                                   rtol=1e-12, atol=1e-12)


def test_zero_embedding_feature_weights_keeps_the_displacement_columns():
    torch.manual_seed(0)
    net = FlowNet3D(FlowNet3DConfig.small(features="xyz"))
    before = net.embedding.mlp[0].conv.weight.detach().clone()   # (128, 2 C + 3): [f2_j, f1_i, x2_j - x1_i]
    net.zero_embedding_feature_weights()
    w = net.embedding.mlp[0].conv.weight
    assert w.shape[1] == 2 * net.sa2.out_channels + 3
    assert bool((w[:, :-3] == 0).all()) and torch.equal(w[:, -3:], before[:, -3:])
    pc1, pc2, _, _ = (torch.from_numpy(a).float() for a in clouds(0, batch=2))
    net(pc1, pc2).square().sum().backward()
    assert float(w.grad[:, :-3].abs().max()) > 0    # the feature weights learn from there


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("features", VARIANTS)
def test_cuda_training_step_matches_cpu(features):
    """One train-mode forward + backward of the small network on the GPU against the CPU, from the
    same weights and clouds, in float64 (the neighbour searches select the same points on both)."""
    torch.manual_seed(0)
    cpu = random_model(features).train()
    gpu = copy.deepcopy(cpu).cuda()
    pc1, pc2, f1, f2 = (torch.from_numpy(a) for a in clouds(3, batch=2))
    inputs = (pc1, pc2) + ((f1, f2) if features == "rgb" else ())
    outs = []
    for model, device in ((cpu, "cpu"), (gpu, "cuda")):
        flow = model(*(x.to(device) for x in inputs))
        flow.square().sum().backward()
        outs.append((flow.cpu(), {k: p.grad.cpu() for k, p in model.named_parameters()}))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-9, atol=1e-9)
    for k, g in outs[0][1].items():
        torch.testing.assert_close(outs[1][1][k], g, rtol=1e-7, atol=1e-8, msg=lambda s, k=k: f"{k}: {s}")
