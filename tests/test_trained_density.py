"""What a model was trained at travels with it: weight files and checkpoints record the density
(points a frame) and the data scale, and `fast.predict_flow`, `fast.evaluate` and `fast.reconstruct`
run a model at its own density unless told otherwise; files written before the record load with a
warning and today's fallback."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

import fast
from fast import evaluate, reconstruct
from fast.checkpoint import TrainedAt, load_checkpoint, model_from_checkpoint, model_from_weights, save_weights
from fast.data.sequences import generate_sequence
from fast.flownet3d import FlowNet3D, FlowNet3DConfig
from fast.training.config import QUICK, TrainConfig
from fast.training.model import build_model
from fast.training.rng import rng_state
from fast.training.runs import Position, checkpoint_record
from reference.flownet3d_config import TRAINED_AT_KEY, read_weights_npz

CONFIG = FlowNet3DConfig(features="xyz", sa_npoints=(64, 32, 16, 8), embedding_k=16)   # 2 x sa1 = 128 points
RECORDED = 96                                                                          # not 128: tells them apart


def _model() -> FlowNet3D:
    torch.manual_seed(0)
    return FlowNet3D(CONFIG).eval()


def _old_weight_file(path) -> None:
    """A weight file as written before the record existed: the same arrays without ``__trained_at__``."""
    save_weights(_model(), path, TrainedAt(RECORDED, 1.0))
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != TRAINED_AT_KEY}
    np.savez(path, **arrays)


def _densities(model, run) -> set[int]:
    """The points a frame each forward pass of `model` saw while `run()` ran."""
    seen = set()
    handle = model.register_forward_pre_hook(lambda m, args: seen.add(int(args[0].shape[1])))
    try:
        run()
    finally:
        handle.remove()
    return seen


def test_a_weight_file_records_what_its_model_was_trained_at_and_the_reference_reads_it(tmp_path):
    path = save_weights(_model(), tmp_path / "w.npz", TrainedAt(RECORDED, 1000.0))
    params, config, record = read_weights_npz(path, trained_at=True)
    assert record == {"npoints": RECORDED, "data_scale": 1000.0} and config == CONFIG
    assert TRAINED_AT_KEY not in params and read_weights_npz(path)[0].keys() == params.keys()
    loaded = model_from_weights(path)
    assert (loaded.trained_npoints, loaded.data_scale) == (RECORDED, 1000.0)
    again = save_weights(loaded, tmp_path / "again.npz")                     # carried on: saved again as it came
    assert read_weights_npz(again, trained_at=True)[2] == record


def test_an_old_weight_file_loads_with_a_note_and_the_old_fallback(tmp_path):
    _old_weight_file(tmp_path / "old.npz")
    assert read_weights_npz(tmp_path / "old.npz", trained_at=True)[2] is None
    with pytest.warns(UserWarning, match="does not say at what density.*written before"):
        model = fast.load_model(str(tmp_path / "old.npz"))
    assert model.trained_npoints is None and model.data_scale is None
    assert fast.inference.default_npoints(model) == 2 * CONFIG.sa_npoints[0]


def test_a_malformed_record_is_refused_naming_the_file(tmp_path):
    path = save_weights(_model(), tmp_path / "w.npz", TrainedAt(RECORDED, 1.0))
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[TRAINED_AT_KEY] = np.array(json.dumps({"npoints": -3}))
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=r"w\.npz: bad training record: npoints"):
        model_from_weights(path)
    with pytest.raises(ValueError, match="npoints"):
        TrainedAt(0)


def test_predict_flow_runs_a_model_at_its_recorded_density(tmp_path):
    model = fast.load_model(str(save_weights(_model(), tmp_path / "w.npz", TrainedAt(RECORDED, 1.0))))
    rng = np.random.default_rng(0)
    pc1, pc2 = rng.uniform(-3, 3, (500, 3)), rng.uniform(-3, 3, (450, 3))
    assert _densities(model, lambda: fast.predict_flow(model, pc1, pc2)) == {RECORDED}
    assert _densities(model, lambda: fast.predict_flow(model, pc1, pc2, npoints=200)) == {200}   # explicit wins


def test_a_training_checkpoint_records_its_density_and_old_ones_fall_back(tmp_path):
    cfg = TrainConfig(**{**QUICK, "npoints": 200, "sa_npoints": (64, 32, 16, 8)})
    model, optimizer, scheduler = build_model(cfg, torch.device("cpu"))
    record = checkpoint_record(cfg, model, optimizer, scheduler, Position(), {}, [rng_state()])
    assert (record["npoints"], record["data_scale"]) == (200, 1.0)
    torch.save(record, tmp_path / "last.pt")
    loaded = fast.load_model(str(tmp_path / "last.pt"))
    assert (loaded.trained_npoints, loaded.data_scale) == (200, 1.0)
    older = {k: v for k, v in record.items() if k not in ("npoints", "data_scale")}   # its run's config says
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert model_from_checkpoint(older).trained_npoints == 200
    oldest = {"model": older["model"], "model_config": older["model_config"]}       # nothing says
    torch.save(oldest, tmp_path / "oldest.pt")
    with pytest.warns(UserWarning, match="does not say at what density"):
        assert model_from_checkpoint(load_checkpoint(tmp_path / "oldest.pt")).trained_npoints is None


@pytest.fixture(scope="module")
def ft3d(tmp_path_factory):
    """A FlowNet3D-format FT3D test split of 300 points a frame."""
    root = tmp_path_factory.mktemp("ft3d")
    (root / "test").mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        p1 = rng.uniform([-4, -2, 3], [4, 2, 10], size=(300, 3))
        flow = np.tile(rng.uniform(-0.5, 0.5, size=3), (300, 1))
        np.savez(root / "test" / f"{i:04d}.npz", points1=p1, points2=p1 + flow, color1=np.zeros((300, 3)),
                 color2=np.zeros((300, 3)), flow=flow, valid_mask1=np.ones(300, bool))
    return root


def test_evaluate_runs_a_model_at_its_recorded_density(ft3d, tmp_path, capsys):
    path = save_weights(_model(), tmp_path / "w.npz", TrainedAt(RECORDED, 1.0))
    evaluate.main([str(path), "--data", str(ft3d)])
    assert f"(2 pairs, {RECORDED} points" in capsys.readouterr().out
    evaluate.main([str(path), "--data", str(ft3d), "--npoints", "200"])
    assert "(2 pairs, 200 points" in capsys.readouterr().out
    _old_weight_file(tmp_path / "old.npz")
    with pytest.warns(UserWarning, match="does not say at what density"):
        evaluate.main([str(tmp_path / "old.npz"), "--data", str(ft3d)])
    assert f"(2 pairs, {2 * CONFIG.sa_npoints[0]} points" in capsys.readouterr().out


SMALL = ["--volume", "24", "--voxel", "0.016", "--downsample", "8", "--no-progress", "--frames", "0:1"]


def test_reconstruct_runs_a_model_at_its_recorded_density(tmp_path):
    bar = generate_sequence(tmp_path / "bar", "bar", "twist", frames=2, seed=0)
    path = save_weights(_model(), tmp_path / "w.npz", TrainedAt(RECORDED, 1.0))

    def npoints(out, *extra):
        assert reconstruct.main([str(bar), "--flow", "model", "--checkpoint", str(path), "--out", str(out),
                                 *SMALL, *extra]) == 0
        return json.loads((out / "summary.json").read_text())["config"]["npoints"]

    assert npoints(tmp_path / "recorded") == RECORDED
    assert npoints(tmp_path / "explicit", "--npoints", "200") == 200
    _old_weight_file(path)
    with pytest.warns(UserWarning, match="does not say at what density"):
        assert npoints(tmp_path / "old") == reconstruct.PipelineConfig.npoints            # today's fallback
