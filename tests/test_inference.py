"""The inference API (`fast.load_model`, `fast.predict_flow`) and the configuration a state dict carries."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

import fast
from conformance.bad_inputs import naming
from fast.checkpoint import save_weights
from fast.flownet3d import FlowNet3D, FlowNet3DConfig
from fast.inference import default_npoints, load_model, predict_flow
from reference.flownet3d_config import read_weights_npz

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")


def small(features="xyz", seed=0, **overrides) -> FlowNet3D:
    torch.manual_seed(seed)
    return FlowNet3D(FlowNet3DConfig.small(features, **overrides)).eval()


# --- no silent model change ------------------------------------------------------------------------

def test_a_state_dict_of_another_configuration_is_refused_naming_the_fields():
    quick = small().state_dict()                      # sa npoints 128 64 16 8, embedding k 16: the paper's shapes
    assert quick["_extra_state"] == {"config": FlowNet3DConfig.small("xyz").to_dict()}
    paper = FlowNet3D(FlowNet3DConfig(features="xyz"))
    before = {k: v.clone() for k, v in paper.state_dict().items() if torch.is_tensor(v)}
    with pytest.raises(ValueError, match=r"embedding_k: 16 vs 64.*sa_npoints: \[128, 64, 16, 8\] vs \[1024"):
        paper.load_state_dict(quick)
    assert all(torch.equal(before[k], v) for k, v in paper.state_dict().items() if torch.is_tensor(v))  # untouched
    same = FlowNet3D(FlowNet3DConfig.small("xyz"))
    same.load_state_dict(quick)
    assert torch.equal(same.head.conv.weight, small().head.conv.weight)
    # a field added to the configuration later is compared as well (whole to_dict)
    other = {**quick, "_extra_state": {"config": {**quick["_extra_state"]["config"], "length_unit": 0.5}}}
    if "length_unit" in FlowNet3DConfig().to_dict():
        with pytest.raises(ValueError, match="length_unit: 0.5 vs 1.0"):
            same.load_state_dict(other)


def test_a_state_dict_without_a_configuration_is_refused_unless_not_strict():
    legacy = {k: v for k, v in small().state_dict().items() if k != "_extra_state"}
    with pytest.raises(ValueError, match="carries no configuration"):
        FlowNet3D(FlowNet3DConfig(features="xyz")).load_state_dict(legacy)
    FlowNet3D(FlowNet3DConfig.small("xyz")).load_state_dict(legacy, strict=False)


def test_load_model_reads_a_legacy_checkpoint_through_its_model_config(tmp_path):
    model = small()
    legacy = {k: v for k, v in model.state_dict().items() if k != "_extra_state"}
    torch.save({"model": legacy, "model_config": model.config.to_dict(), "config": {"npoints": 256}}, tmp_path / "old.pt")
    loaded = load_model(tmp_path / "old.pt")
    assert loaded.config == model.config and loaded.trained_npoints == 256 and not loaded.training
    assert torch.equal(loaded.head.conv.weight, model.head.conv.weight)
    # a checkpoint whose model_config is not the configuration its weights were saved with
    torch.save({"model": model.state_dict(), "model_config": FlowNet3DConfig(features="xyz").to_dict()},
               tmp_path / "mixed.pt")
    with pytest.raises(ValueError, match=r"mixed.pt.*embedding_k: 16 vs 64"):
        load_model(tmp_path / "mixed.pt")


# --- load_model: shipped names, weights files, checkpoints ------------------------------------------

@pytest.mark.filterwarnings("ignore:.*does not say at what density:UserWarning")  # stand-in weights carry none
def test_load_model_resolves_shipped_names_and_lists_them_when_unknown(tmp_path):
    model = small(seed=3)
    save_weights(model, tmp_path / "flownet3dpp-xyz.npz")
    loaded = load_model("flownet3dpp-xyz", models_dir=tmp_path)
    assert isinstance(loaded, FlowNet3D) and loaded.config == model.config and not loaded.training
    assert torch.equal(loaded.sa1.mlp[0].conv.weight, model.sa1.mlp[0].conv.weight)
    assert default_npoints(loaded) == 2 * 128
    with pytest.raises(ValueError, match=r"no model named 'flownet3d-xyz'.*\['flownet3dpp-xyz'\].*flownet3d-xyz"):
        load_model("flownet3d-xyz", models_dir=tmp_path)           # a shipped name whose file is absent
    with pytest.raises(ValueError, match=r"no model named 'nope'.*ships \['flownet3d-xyz', 'flownet3dpp-xyz'\]"):
        load_model("nope", models_dir=tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        load_model(tmp_path / "missing.npz")
    # the same file as a path; and readable without torch
    assert load_model(tmp_path / "flownet3dpp-xyz.npz").config == model.config
    assert read_weights_npz(tmp_path / "flownet3dpp-xyz.npz")[1] == model.config


def test_shipped_models_are_package_data():
    tomllib = pytest.importorskip("tomllib")
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "models/*.npz" in setup["package-data"]["fast"], "fast/models/*.npz must be package data"
    for name in fast.inference.shipped_models():       # whatever is shipped loads, strictly, without torch too
        assert read_weights_npz(fast.inference.MODELS_DIR / f"{name}.npz")[1].features == "xyz"


# --- predict_flow ---------------------------------------------------------------------------------

class PointwiseModel(torch.nn.Module):
    """Flow = a fixed function of each point alone, and records every chunk it is given: a chunked
    prediction must then equal the function on every point, whatever the chunks were."""

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.w = torch.nn.Parameter(torch.tensor([0.5, -1.0, 2.0]))
        self.calls = []

    def forward(self, pc1, pc2, feat1=None, feat2=None):
        self.calls.append((tuple(pc1.shape), tuple(pc2.shape)))
        return torch.sin(pc1) * self.w + pc2.mean(dim=1, keepdim=True) * 0


def test_large_clouds_go_through_in_chunks_of_npoints_and_every_point_gets_its_flow():
    model = PointwiseModel(FlowNet3DConfig.small("xyz"))         # sa1 samples 128 points
    rng = np.random.default_rng(0)
    pc1, pc2 = rng.normal(size=(1000, 3)).astype(np.float32), rng.normal(size=(700, 3)).astype(np.float32)
    flow = predict_flow(model, pc1, pc2, npoints=256, chunks_per_pass=3)
    assert isinstance(flow, np.ndarray) and flow.shape == (1000, 3) and flow.dtype == np.float32
    np.testing.assert_allclose(flow, np.sin(pc1) * [0.5, -1.0, 2.0], rtol=1e-6, atol=1e-7)
    # ceil(1000 / 256) = 4 chunks, 3 then 1 per pass; each sees 256 points of each frame
    assert model.calls == [((3, 256, 3), (3, 256, 3)), ((1, 256, 3), (1, 256, 3))]
    model.calls.clear()
    predict_flow(model, pc1, pc2, npoints=256, reorderings=2)
    assert sum(c[0][0] for c in model.calls) == 8              # 2 rounds of 4 chunks
    model.calls.clear()
    predict_flow(model, pc1[:100], pc2[:300], npoints=256)      # fewer than sa1's 128: padded, still 100 out
    assert model.calls == [((1, 128, 3), (1, 256, 3))]


def test_predict_flow_of_a_real_model_on_a_large_cloud():
    """A FlowNet3D on clouds 4x its training size: one finite flow per point; a cloud of the training
    size is the network on it, in one pass."""
    model = small()
    rng = np.random.default_rng(1)
    pc1 = rng.uniform(-2, 2, (1000, 3))
    pc2 = pc1[:800] + [0.1, 0.0, 0.0]
    flow = predict_flow(model, pc1, pc2)                           # float64 in, float32 model: float64 out
    assert flow.shape == (1000, 3) and flow.dtype == np.float64 and np.isfinite(flow).all()
    sub = predict_flow(model, pc1[:256], pc2[:256])
    with torch.no_grad():
        direct = model(torch.tensor(pc1[:256], dtype=torch.float32), torch.tensor(pc2[:256], dtype=torch.float32))
    np.testing.assert_allclose(sub, direct.double().numpy(), atol=1e-6)


class Frame2Mean(PointwiseModel):
    """Flow = the mean of the frame-2 points a chunk was given: depends on the draw."""

    def forward(self, pc1, pc2, feat1=None, feat2=None):
        return pc2.mean(dim=1, keepdim=True).expand_as(pc1) * self.w


def test_repeated_sampling_is_repeatable_and_draws_from_the_generator():
    model = Frame2Mean(FlowNet3DConfig.small("xyz"))
    rng = np.random.default_rng(4)
    pc1, pc2 = rng.normal(size=(900, 3)), rng.normal(size=(2000, 3))
    a = predict_flow(model, pc1, pc2, npoints=256)
    np.testing.assert_array_equal(a, predict_flow(model, pc1, pc2, npoints=256))   # seeded by default
    b = predict_flow(model, pc1, pc2, npoints=256, generator=torch.Generator().manual_seed(9))
    assert not np.allclose(a, b)
    # many reorderings: each point's flow tends to the mean over all of frame 2
    many = predict_flow(model, pc1, pc2, npoints=256, reorderings=40)
    assert np.abs(many - pc2.mean(0) * [0.5, -1.0, 2.0]).max() < np.abs(a - pc2.mean(0) * [0.5, -1.0, 2.0]).max()


def test_predict_flow_keeps_the_kind_shape_dtype_and_batching():
    model = small("rgb")
    g = torch.Generator().manual_seed(2)
    pc1, pc2 = torch.randn(2, 300, 3, generator=g, dtype=torch.float64), torch.randn(2, 200, 3, generator=g, dtype=torch.float64)
    c1, c2 = torch.rand(2, 300, 3, generator=g, dtype=torch.float64), torch.rand(2, 200, 3, generator=g, dtype=torch.float64)
    out = predict_flow(model, pc1, pc2, c1, c2)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 300, 3) and out.dtype == torch.float64
    one = predict_flow(model, pc1[1], pc2[1], c1[1], c2[1])        # unbatched: (N, 3) out
    assert one.shape == (300, 3)
    np_out = predict_flow(model, pc1[1].numpy(), pc2[1].numpy(), c1[1].numpy(), c2[1].numpy())
    assert isinstance(np_out, np.ndarray)
    np.testing.assert_allclose(np_out, one.detach().numpy())
    assert one.requires_grad and not torch.is_tensor(np_out)       # torch in: the caller's grad mode
    assert model.training is False
    model.train()
    predict_flow(model, pc1[1], pc2[1], c1[1], c2[1])
    assert model.training                                          # the mode it was in
    with pytest.raises(ValueError, match="both be batched"):
        predict_flow(model, pc1, pc2[0], c1, c2[0])
    with pytest.raises(ValueError, match="together"):
        predict_flow(model, pc1, pc2, c1)


def test_scale_is_undone_on_the_flow():
    model = PointwiseModel(FlowNet3DConfig.small("xyz"))
    pc = np.random.default_rng(3).normal(size=(200, 3))
    got = predict_flow(model, pc, pc, scale=0.5)                   # one factor = all three axes
    np.testing.assert_allclose(got, np.sin(pc * 0.5) * [0.5, -1.0, 2.0] / 0.5, rtol=1e-6)
    np.testing.assert_allclose(predict_flow(model, pc, pc, scale=(0.5, 0.5, 0.5)), got)
    with pytest.raises(ValueError, match=naming("scale")):
        predict_flow(model, pc, pc, scale=(1.0, 2.0))


# --- the README's example runs ----------------------------------------------------------------------

def readme_block(title: str) -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.filterwarnings("ignore:.*does not say at what density:UserWarning")  # stand-in weights carry none
def test_readme_inference_example_runs(tmp_path, monkeypatch):
    for name in ("flownet3d-xyz", "flownet3dpp-xyz"):               # stand-ins for the shipped weights
        save_weights(small(), tmp_path / f"{name}.npz")
    monkeypatch.setattr(fast.inference, "MODELS_DIR", tmp_path)
    scope: dict = {}
    exec(compile(readme_block("Predict scene flow on your clouds"), "README.md", "exec"), scope)
    assert scope["flow"].shape == scope["pc1"].shape
