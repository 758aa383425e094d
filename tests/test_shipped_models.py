"""The two shipped models: present, small, loadable by name, and run by the NumPy reference alike.

`fast/models/flownet3d-xyz.npz` and `flownet3dpp-xyz.npz` are trained by the commands of their
model card (`fast/models/README.md`, written by `benchmarks/model_card.py`). The reference forward
(`reference.flownet3d`, no torch) must give the fast model's flow on them, and each must do better
than predicting no motion on pairs it never saw: a wrong export (the wrong unit of length, a
checkpoint of another configuration, untrained weights) fails here.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

import fast
from fast.data.synthetic import builtin_dataset
from reference.flownet3d import flownet3d_forward
from reference.flownet3d_config import read_weights_npz

NAMES = ("flownet3d-xyz", "flownet3dpp-xyz")


@pytest.mark.parametrize("name", NAMES)
def test_shipped_model_is_small_and_loads_by_name(name):
    path = fast.inference.MODELS_DIR / f"{name}.npz"
    assert path.is_file(), f"{path} is missing: the package ships it (benchmarks/model_card.py writes it)"
    assert path.stat().st_size <= 6 * 2**20
    model = fast.load_model(name)
    params, config = read_weights_npz(path)
    assert model.config == config and config.features == "xyz" and config.length_unit != 1.0


@pytest.mark.parametrize("name", NAMES)
def test_reference_forward_runs_the_shipped_weights(name):
    params, config = read_weights_npz(fast.inference.MODELS_DIR / f"{name}.npz")
    rng = np.random.default_rng(0)
    pc1 = rng.uniform(-3.0, 3.0, (256, 3))
    pc2 = pc1 + np.array([0.2, 0.0, -0.1])
    want = flownet3d_forward(params, pc1, pc2, config=config)
    model = fast.load_model(name).double()
    with torch.no_grad():
        got = model(torch.from_numpy(pc1), torch.from_numpy(pc2)).numpy()
    assert np.abs(got - want).max() <= 1e-6 * max(np.abs(want).max(), 1e-3)


@pytest.fixture(scope="module")
def unseen_pairs():
    """16 pairs of the built-in generator with a seed neither model trained on, in the models' crop."""
    root = builtin_dataset(n_train=1, n_test=16, seed=11, npoints=1024, progress=False, crop=0.5)
    return fast.data.FlyingThings3D(root, npoints=256, train=False, seed=0)


@pytest.mark.parametrize("name", NAMES)
def test_shipped_model_beats_zero_flow_on_unseen_pairs(name, unseen_pairs):
    model = fast.load_model(name)
    errors, zero = [], []
    for i in range(len(unseen_pairs)):
        s = unseen_pairs[i]
        flow = fast.predict_flow(model, s["pc1"].numpy(), s["pc2"].numpy())
        m = s["mask"].numpy() > 0
        gt = s["flow"].numpy()
        errors.append(np.linalg.norm(flow - gt, axis=1)[m].mean())
        zero.append(np.linalg.norm(gt, axis=1)[m].mean())
    assert np.mean(errors) < 0.8 * np.mean(zero), f"EPE {np.mean(errors):.4f} against zero flow's {np.mean(zero):.4f}"


#: what the README's inference example prints for each model (its "It prints" block)
README_FIGURES = {
    "flownet3dpp-xyz": dict(epe=0.202, zero=0.261, within=0.07, mean=(0.164, -0.018, 0.102), shift_epe=0.101),
    "flownet3d-xyz": dict(epe=0.213, zero=0.261, within=0.04, mean=(0.193, 0.009, 0.123), shift_epe=0.089),
}


def _readme_example() -> str:
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## Predict scene flow on your clouds"):]
    return section[section.index("```python\n") + 10:section.index("```\n", section.index("```python\n") + 10)]


@pytest.mark.parametrize("name", NAMES)
def test_readme_example_prints_what_the_readme_says(name, capsys):
    """The README's example run as written (the model swapped for `flownet3d-xyz`): its printed
    figures are the README's, so text and code cannot drift apart, and each model is held to them."""
    code = _readme_example()
    assert 'fast.load_model("flownet3dpp-xyz")' in code
    exec(compile(code.replace("flownet3dpp-xyz", name), "README.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    want = README_FIGURES[name]
    nums = [float(x) for x in re.findall(r"-?\d+\.\d+|\d+(?=%)", out[0])]
    assert nums[0] == pytest.approx(want["epe"], abs=0.002) and nums[1] == pytest.approx(want["zero"], abs=0.0005)
    assert nums[2] / 100 == pytest.approx(want["within"], abs=0.01)
    mean = [float(x) for x in re.findall(r"-?\d+\.\d+", out[1].split("on average")[1])]
    assert mean[:3] == pytest.approx(want["mean"], abs=0.002) and mean[3] == pytest.approx(want["shift_epe"], abs=0.002)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert f"{want['epe']:.3f}" in readme and f"{want['shift_epe']:.3f} m" in readme
