# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     name: python3
# ---

# %% [markdown]
# # 10. FlowNet3D against FlowNet3D++
#
# The paper's subject in one comparison: the same network trained with FlowNet3D's loss,
# $\mathcal L_2$, and with FlowNet3D++'s,
#
# $$ \mathcal L = \mathcal L_2 + 1.3\, \mathcal L_{pp} + 0.9\, \mathcal L_{\cos}, $$
#
# and the paper's claims about it: better flow on FlyingThings3D (Table 1) and on KITTI (Table 2),
# each term helping (the ablation, Tables 4 and 5), faster training, and a better reconstruction
# (Table 3). This tutorial runs the two models the package ships, `fast.load_model("flownet3d-xyz")`
# and `fast.load_model("flownet3dpp-xyz")` (coordinates only, trained on the built-in data on a CPU:
# `fast/models/README.md`), on pairs neither saw, draws their flow, scores it under both metric
# protocols, and then reads the project's ablation, 4 losses x 3 seeds
# (`benchmarks/results/ablation.md`), to say where the paper's claim holds here and where it does not.
#
# **Every number that depends on the shipped weights is in the `EXPECTED` block below** (with its
# tolerance), computed by this run and checked against it where it is computed; the prose states no
# such number, and the verdicts about them are printed by the code. When the models are retrained,
# that block is the one edit. The ablation's numbers come from its committed results file and are
# quoted in the prose.

# %%
import json
import tempfile
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
import torch

import fast
from _tutorial import HERE, check_quoted, optional_shared_data, pick, save, table
from fast.data import KITTI, FlyingThings3D
from fast.data.prepare_kitti import prepare
from fast.data.synthetic import generate
from fast.evaluation import evaluate_model, summarise
from reference import scene_flow_metrics as reference_metrics

MODELS = {"FlowNet3D": "flownet3d-xyz", "FlowNet3D++": "flownet3dpp-xyz"}

# The shipped weights' numbers: held-out synthetic pairs (256 at full size, the model card's seed-7
# set; the first 16 under TUTORIAL_SMALL) under both protocols, and the KITTI sample. (value, +-).
KITTI_EXPECTED = {"FlowNet3D": {"epe": (0.2716, 0.003), "ade_deg": (43.3, 1.0)},      # 256 points in both sizes
                  "FlowNet3D++": {"epe": (0.2721, 0.003), "ade_deg": (47.4, 1.0)},
                  "zero flow": {"epe": (0.3694, 0.001)}}
EXPECTED = pick(
    {"synthetic": {"FlowNet3D": {"flownet3d": {"epe": (0.2262, 0.002), "acc10": (0.129, 0.005), "ade_deg": (40.1, 0.5)},
                                 "hpl": {"acc10": (0.129, 0.005)}},
                   "FlowNet3D++": {"flownet3d": {"epe": (0.2217, 0.002), "acc10": (0.175, 0.005), "ade_deg": (38.7, 0.5)},
                                   "hpl": {"acc10": (0.175, 0.005)}},
                   "zero flow": {"flownet3d": {"epe": (0.3783, 0.001)}}},
     "kitti": KITTI_EXPECTED},
    {"synthetic": {"FlowNet3D": {"flownet3d": {"epe": (0.2195, 0.002), "acc10": (0.128, 0.005), "ade_deg": (36.58, 0.5)},
                                 "hpl": {"acc10": (0.128, 0.005)}},
                   "FlowNet3D++": {"flownet3d": {"epe": (0.2238, 0.002), "acc10": (0.1631, 0.005), "ade_deg": (37.83, 0.5)},
                                   "hpl": {"acc10": (0.1631, 0.005)}},
                   "zero flow": {"flownet3d": {"epe": (0.3842, 0.001)}}},
     "kitti": KITTI_EXPECTED})


def flat(nested: dict, prefix: str = "") -> dict:
    """{"a": {"b": x}} -> {"a/b": x}: the form `check_quoted` takes."""
    out = {}
    for key, value in nested.items():
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}/"))
        else:
            out[prefix + key] = value
    return out


models = {label: fast.load_model(name) for label, name in MODELS.items()}
for label, model in models.items():
    c = model.config
    print(f"{label} ({MODELS[label]}): {c.features}, sa npoints {c.sa_npoints}, embedding k {c.embedding_k}, "
          f"length unit {c.length_unit} m, {sum(p.numel() for p in model.parameters())} weights")

# %% [markdown]
# ## Held-out synthetic pairs
#
# The models were trained on pairs of the built-in generator with seed 0; these come from seed 7,
# the same kind of scene (ray-cast primitives with their own rigid motions and a moving camera,
# the central half of the image, 1024 points a file), which neither model nor its model selection
# saw. `fast.evaluate.evaluate_model` is what `python -m fast.evaluate` runs: each pair at the
# models' training density (256 points a frame), the model beside zero flow, both protocols.

# %%
work = Path(tempfile.mkdtemp(prefix="flownet3dpp-tutorial10-"))
n_pairs = pick(256, 16)
heldout = generate(work / "heldout", 0, n_pairs, seed=7, npoints=1024, crop=0.5)
dataset = FlyingThings3D(heldout, npoints=256, train=False, cache_dir=work / "normals")
loader = torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=False)
per_sample = {label: evaluate_model(model, loader) for label, model in models.items()}
synthetic = {label: {p: summarise(r["model"][p]) for p in ("flownet3d", "hpl")} for label, r in per_sample.items()}
synthetic["zero flow"] = {p: summarise(per_sample["FlowNet3D"]["zero"][p]) for p in ("flownet3d", "hpl")}

rows = [(f"{label} [{p}]", m["epe"], 100 * m["acc05"], 100 * m["acc10"], m["ade_deg"], 100 * m["outliers"])
        for label, by_p in synthetic.items() for p, m in by_p.items()]
print(f"{len(dataset)} held-out pairs, 256 points a frame")
print(table(rows, ("model [protocol]", "EPE (m)", "ACC05 %", "ACC10 %", "ADE (deg)", "outliers %")))
check_quoted(flat({"synthetic": synthetic}), flat({"synthetic": EXPECTED["synthetic"]}))

# %% [markdown]
# ### The two protocols
#
# FlowNet3D's evaluation counts a point as accurate at threshold $t$ when
#
# $$ \|\mathbf v - \mathbf v^{gt}\| \le t \quad\text{or}\quad \frac{\|\mathbf v - \mathbf v^{gt}\|}{\|\mathbf v^{gt}\|} \le t ; $$
#
# HPLFlowNet's (and most later papers') uses the strict $<$ and divides by $\|\mathbf v^{gt}\| + 10^{-4}$
# (tutorial 4 builds a point that one protocol counts and the other does not). EPE and ADE do not
# depend on the protocol. On these scenes the two agree to the digits printed above: a flow
# exactly on a threshold, or a ground truth of zero, never occurs on continuous data, so the
# protocol matters when comparing with published tables, not for ranking these two models. The
# reference computes the same figures (one pair, both protocols):

# %%
batch = next(iter(loader))
with torch.no_grad():
    pred0 = fast.predict_flow(models["FlowNet3D++"], batch["pc1"][:1], batch["pc2"][:1])[0].double().numpy()
gt0, mask0 = batch["flow"][0].double().numpy(), batch["mask"][0].numpy().astype(bool)
parity = max(abs(float(fast.scene_flow_metrics(torch.from_numpy(pred0), torch.from_numpy(gt0), torch.from_numpy(mask0),
                                               protocol=p)[k])
                 - float(reference_metrics(pred0, gt0, mask=mask0, protocol=p)[k]))
             for p in ("flownet3d", "hpl") for k in ("epe", "acc05", "acc10", "ade_deg", "outliers"))
print(f"max |fast - reference| over the metrics of one pair, both protocols: {parity:.2e}")
assert parity < 1e-9

# %% [markdown]
# ## The KITTI sample
#
# One scene of KITTI Scene Flow 2015, converted by `fast.data.prepare_kitti` as FlowNet3D's KITTI
# files are (disparities and optical flow to 3D, depth under 35 m, the ground removed). The models
# never saw KITTI: this is the transfer of Table 2, on one scene, so a noisy figure. In a clone
# without the project's real-data samples the section says so and is skipped.

# %%
kitti_raw = optional_shared_data("kitti_sf2015")
kitti, kitti_pair = None, None
if kitti_raw is not None:
    prepare(kitti_raw, work / "kitti")
    kitti_set = KITTI(work / "kitti", npoints=256, cache_dir=work / "normals")
    kitti_loader = torch.utils.data.DataLoader(kitti_set, batch_size=1)
    kitti_results = {label: evaluate_model(model, kitti_loader, protocols=("flownet3d",))
                     for label, model in models.items()}
    kitti = {label: summarise(r["model"]["flownet3d"]) for label, r in kitti_results.items()}
    kitti["zero flow"] = summarise(kitti_results["FlowNet3D"]["zero"]["flownet3d"])
    print(table([(label, m["epe"], 100 * m["acc10"], m["ade_deg"], 100 * m["outliers"]) for label, m in kitti.items()],
                ("KITTI, 256 points", "EPE (m)", "ACC10 %", "ADE (deg)", "outliers %")))
    check_quoted(flat({"kitti": kitti}), flat({"kitti": EXPECTED["kitti"]}))
    kitti_pair = KITTI(work / "kitti", npoints=pick(4096, 1024))[0]

# %% [markdown]
# ## The flow, drawn
#
# Frame 1 from above (x across, z the depth from the camera). The left column colours each point
# by the length of its true flow; the other two by the end-point error of each model's prediction,
# on the same scale (dark: right; yellow: wrong by as much as the flow is long). The flows are a few
# tenths of a metre in scenes tens of metres wide, too short to draw as arrows at this size. The
# whole frame goes through the network in chunks of its training density (`fast.predict_flow`'s
# repeated sampling).

# %%
pair = FlyingThings3D(heldout, npoints=1024, train=False, cache_dir=work / "normals")[0]
pairs = {"held-out synthetic pair": pair} | ({"KITTI sample": kitti_pair} if kitti_pair is not None else {})
fig, axes = plt.subplots(len(pairs), 3, figsize=(15, 4.8 * len(pairs)), squeeze=False)
for row, (name, p) in enumerate(pairs.items()):
    pc1, pc2, gt = (np.asarray(p[k], np.float64) for k in ("pc1", "pc2", "flow"))
    mask = np.asarray(p["mask"], bool)
    flows = {"ground truth": gt} | {label: fast.predict_flow(model, pc1, pc2) for label, model in models.items()}
    vmax = float(np.percentile(np.linalg.norm(gt, axis=1), 98))
    lo, hi = np.percentile(pc1[:, [0, 2]], 1, axis=0), np.percentile(pc1[:, [0, 2]], 99, axis=0)
    for ax, (label, flow) in zip(axes[row], flows.items()):
        err = np.linalg.norm(flow - gt, axis=1)
        truth = label == "ground truth"
        sc = ax.scatter(pc1[:, 0], pc1[:, 2], c=np.linalg.norm(gt, axis=1) if truth else err, s=4, cmap="viridis",
                        vmin=0, vmax=vmax, rasterized=True)
        ax.set_title(f"{name}: {'length of the true flow' if truth else f'{label}, EPE {err[mask].mean():.3f} m'}",
                     fontsize=10)
        ax.set(xlabel="x (m)", ylabel="z (m)", xlim=(lo[0] - 1, hi[0] + 1), ylim=(lo[1] - 1, hi[1] + 1))
        ax.set_aspect("equal", adjustable="datalim")
        fig.colorbar(sc, ax=ax, fraction=0.046, label="|flow| (m)" if truth else "end-point error (m)")
fig.tight_layout()
save(fig, "10_flow_pictures")

# %% [markdown]
# ## Where the paper's claim holds here
#
# The verdicts on the shipped models, computed from the figures above (one training seed each, a
# few thousand CPU steps: `fast/models/README.md`; a difference between two such runs is not yet a
# finding):

# %%
verdicts = []
a, b = synthetic["FlowNet3D"]["flownet3d"], synthetic["FlowNet3D++"]["flownet3d"]
zero = synthetic["zero flow"]["flownet3d"]["epe"]
for key, better in (("epe", "lower"), ("acc10", "higher"), ("ade_deg", "lower")):
    ahead = (b[key] < a[key]) if better == "lower" else (b[key] > a[key])
    verdicts.append(f"held-out synthetic {key}: FlowNet3D++ {'ahead' if ahead else 'behind'} "
                    f"({b[key]:.4g} against {a[key]:.4g})")
print("\n".join(verdicts))
print(f"both below zero flow's EPE ({zero:.4f}): {a['epe'] / zero:.2f} x and {b['epe'] / zero:.2f} x")
if kitti is not None:
    print(f"KITTI EPE: FlowNet3D++ {kitti['FlowNet3D++']['epe']:.4f} against {kitti['FlowNet3D']['epe']:.4f}, "
          f"zero flow {kitti['zero flow']['epe']:.4f}")

# %% [markdown]
# The reconstruction benchmark (`benchmarks/results/reconstruction_accuracy.md`, three generated deforming
# sequences, made with the shipped models of its date) is the paper's Table 3. Its mean mesh errors:

# %%
recon = json.loads((HERE.parent / "benchmarks" / "results" / "reconstruction_accuracy.json").read_text())
methods = list(dict.fromkeys(key.split("|")[1] for key in recon))
recon_mean = {m: float(np.mean([v["mean"] for k, v in recon.items() if k.endswith("|" + m)])) for m in methods}
print(table([(m, recon_mean[m]) for m in methods], ("method", "mean mesh error (mm)")))
recon_order = recon_mean["KF + FlowNet3D++"] < recon_mean["KF + FlowNet3D"] < recon_mean["KillingFusion"]
print("Table 3's order (KF + FlowNet3D++ < KF + FlowNet3D < KillingFusion):", "holds" if recon_order else "does not hold")

# %% [markdown]
# ## The ablation: 4 losses x 3 seeds (paper Tables 4 and 5)
#
# The shipped pair is one seed per loss. The ablation (`python benchmarks/ablation.py`) trained each
# of $\mathcal L_2$, $+\mathcal L_{pp}$, $+\mathcal L_{\cos}$ and both with seeds 0, 1, 2 by the
# no-argument run's recipe (tutorial 5: 640 pairs, 1600 steps, decimetres) and scored the final
# weights on 64 held-out pairs. Its results file holds every run's curve; read back here:

# %%
ablation = json.loads((HERE.parent / "benchmarks" / "results" / "ablation_xyz.json").read_text())
losses = list(ablation["ratios"])
epe = {loss: np.array(ablation["test"][loss]["epe"]) for loss in losses}
print(table([(loss, float(epe[loss].mean()), float(epe[loss].std(ddof=1)),
              100 * float(np.mean(ablation["test"][loss]["acc10"])), float(np.mean(ablation["test"][loss]["ade_deg"])))
             for loss in losses], ("loss", "EPE (m), mean of 3", "std", "ACC10 %", "ADE (deg)")))


def welch_t(x: np.ndarray, y: np.ndarray) -> float:
    return float((x.mean() - y.mean()) / np.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y)))


curves = {loss: np.array(ablation["ratios"][loss]) for loss in losses}        # (seeds, epochs)
first_08 = {loss: [int(np.argmax(c < 0.8)) + 1 for c in curves[loss]] for loss in losses}
ablation_numbers = {"epe_l2": float(epe["l2"].mean()), "epe_l2pp": float(epe["l2+pp"].mean()),
                    "epe_l2cos": float(epe["l2+cos"].mean()), "epe_l2ppcos": float(epe["l2+pp+cos"].mean()),
                    "welch_t_ppcos_vs_l2": welch_t(epe["l2+pp+cos"], epe["l2"]),
                    "first_below_0.8_l2_mean": float(np.mean(first_08["l2"])),
                    "first_below_0.8_l2pp_mean": float(np.mean(first_08["l2+pp"])),
                    "first_below_0.8_l2ppcos_mean": float(np.mean(first_08["l2+pp+cos"]))}
check_quoted(ablation_numbers, {"epe_l2": (0.2450, 5e-4), "epe_l2pp": (0.2378, 5e-4), "epe_l2cos": (0.2635, 5e-4),
                                "epe_l2ppcos": (0.2614, 5e-4), "welch_t_ppcos_vs_l2": (3.42, 0.01),
                                "first_below_0.8_l2_mean": (12.33, 0.01), "first_below_0.8_l2pp_mean": (10.33, 0.01),
                                "first_below_0.8_l2ppcos_mean": (14.0, 0.01)})

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
colours = dict(zip(losses, ("C3", "C2", "C1", "C0")))
for loss in losses:
    c = curves[loss]
    epochs = np.arange(1, c.shape[1] + 1)
    axes[0].plot(epochs, c.mean(axis=0), c=colours[loss], label=loss)
    axes[0].fill_between(epochs, c.min(axis=0), c.max(axis=0), color=colours[loss], alpha=0.15, lw=0)
axes[0].axhline(1.0, ls="--", c="0.3", label="zero flow")
axes[0].axhline(0.8, ls=":", c="0.5", label="0.8 x zero flow")
axes[0].set(xlabel="epoch (80 steps of batch 8)", ylabel="held-out EPE / zero flow's",
            title="convergence: mean of 3 seeds, band = their range")
axes[0].legend(fontsize=8)
paper_epe = {"l2": 0.1705, "l2+pp": 0.1567, "l2+cos": 0.1615, "l2+pp+cos": 0.1556}     # Table 4 (xyz), 150 epochs
x = np.arange(len(losses))
axes[1].bar(x - 0.2, [paper_epe[loss] / paper_epe["l2"] for loss in losses], 0.4, color="0.6")
axes[1].bar(x + 0.2, [epe[loss].mean() / epe["l2"].mean() for loss in losses], 0.4,
            yerr=[epe[loss].std(ddof=1) / epe["l2"].mean() for loss in losses], color=[colours[loss] for loss in losses],
            capsize=4)
axes[1].axhline(1.0, c="k", lw=0.8)
axes[1].set_xticks(x, losses)
axes[1].set_ylim(0.85, 1.12)
axes[1].set(ylabel="final EPE / that of l2",
            title="final EPE against L2 alone (lower: better)\ngrey: paper, Table 4; colour: here, 3 seeds (bar: std)")
save(fig, "10_ablation")

# %% [markdown]
# ### Reading it
#
# - **Where the claim holds:** point-to-plane helps. $\mathcal L_2 + \mathcal L_{pp}$ ends lowest
#   (EPE 0.2378 against 0.2450 m for $\mathcal L_2$, mean of 3 seeds, within the seeds' spread) and
#   is the first under 0.8 of zero flow's EPE (epoch 10.3 on average against 12.3): the paper's
#   "faster and better" for that term.
# - **Where it does not:** the cosine term costs more than point-to-plane gains at this budget.
#   $\mathcal L_2 + \mathcal L_{\cos}$ ends at 0.2635 m and the full FlowNet3D++ loss at 0.2614 m,
#   behind $\mathcal L_2$ beyond the seed spread (Welch $t = 3.42$), and reaches 0.8 of zero flow's
#   later (epoch 14.0), where Table 4 puts the full loss first (EPE 0.1556 against 0.1705).
# - **Why it may differ:** these runs are 1600 steps of 256 points on the procedural data; the
#   paper's are about 190k steps of 2048 points on FlyingThings3D. Near a zero prediction the cosine
#   distance's gradient grows as $1/\|\mathbf v\|$ whatever the flow, so early steps chase the
#   directions of tiny vectors; the cosine variants were still improving at epoch 20. The
#   regime the paper's claim is about was not reached on this CPU, so this neither confirms nor
#   refutes it there.
# - **The shipped pair and the reconstruction** (the verdicts printed above) are one seed each:
#   read them beside the ablation, not instead of it.

# %% [markdown]
# ## Summary
#
# - `fast.load_model` gives the two shipped models; `fast.evaluate.evaluate_model` scores them with
#   zero flow beside them under FlowNet3D's and HPLFlowNet's protocols, which agree on these scenes.
# - Both models beat zero flow on unseen synthetic pairs; neither is near the paper's accuracy.
# - The ablation with 3 seeds reproduces the point-to-plane term's gain and not the cosine term's:
#   at this budget FlowNet3D++'s full loss ends behind $\mathcal L_2$.
#
# ## Exercises
#
# 1. Evaluate with `evaluate_model(model, loader, reorderings=10)` (FlowNet3D's repeated sampling). You
#    should see the EPE of both models fall by a few millimetres and their order stay.
# 2. Evaluate the KITTI sample at `npoints=2048` instead of 256. You should see both models get
#    worse: they only ever saw clouds of 256 points, and at 2048 the neighbourhoods are denser than
#    their radii were trained for.
# 3. In the ablation curves, compare epochs 1-3. You should see the two cosine variants start above
#    zero flow's EPE (about 1.1 of it) where $\mathcal L_2$ and $\mathcal L_2 + \mathcal L_{pp}$
#    start near 1.0: the cosine term's large early gradients.

# %%
results = {"synthetic": synthetic, "kitti": kitti, "parity": parity, "ablation": ablation_numbers,
           "recon_mean": recon_mean, "recon_order": recon_order, "verdicts": verdicts, "n_pairs": len(dataset)}
