"""Wall time and achieved GFLOP/s of Algorithm 1 (bnsae.training) on a Cornell-sized problem.

Data: *synthetic*, Cornell-sized (6,326 training and 1,582 test vectors of
4,032 inputs, 7 channel blocks): a 32-dimensional latent factor model
``x = z A + noise`` times a random block-structured mask, label ``y`` a noisy
logistic function of the latent (Bayes accuracy about 92%). Networks are
200-200 with the paper profile's iterations (``bnsae.config.PROFILES["paper"]``).

FLOPs are counted analytically: 2*N*in*out per matmul; per function
evaluation, layer-1 pretraining does 5 (N, 4032, 200) matmuls (encoder
forward, decoder forward, decoder backward x2, encoder backward), layer-2
pretraining 5 (N, 200, 200), fine-tuning 2 (N, 4032, 200) + 3 (N, 200, 200) +
3 (N, 200, 2), the softmax 2 (N, 200, 2); each supervised iteration adds a
forward pass of the test set. Evaluations include every L-BFGS line-search
evaluation (Adam: one full-data pass per epoch). Efficiency = achieved GFLOP/s
over this machine's float32 ``torch.mm`` peak (2048 x 2048, ``bnsae.timing.matmul_peak_gflops``,
measured in the same run).

    .venv/bin/python benchmarks/train.py                      # timing, last line JSON
    .venv/bin/python benchmarks/train.py --quick              # a quarter of the rows (1,582 / 396 / 396), same schedule
    .venv/bin/python benchmarks/train.py --compare-optimizers # + L-BFGS vs Adam (validation accuracy, seconds)
    .venv/bin/python benchmarks/train.py --compare-with ROOT  # + another checkout, alternately in this process
    BNSAE_HOME=/tmp/me .venv/bin/python benchmarks/train.py --finetune-sweep 3e-5,1e-4,3e-4,1e-3
        # fine-tuning lr by VALIDATION accuracy (TrainConfig doc): paper-profile synthetic 885-image set,
        # seed-0 split, its training rows split 80/20 again (seed 100); test rows never used

``--compare-with ROOT`` trains sae+bnsae with this checkout's ``training.train_model`` and with the
one at ``ROOT`` (e.g. the code before a change), alternately, ``--compare-repeats`` times each, on
the same data and the paper profile of each checkout (benchmarks/versions.py), and prints the ratio
of the median seconds (other / this: above 1, this checkout is faster) and whether the two
histories agree.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from bnsae import config, training
from bnsae.timing import PEAK_N, matmul_peak_gflops
from bnsae.paper import PAPER_TABLE3
from versions import alternate, load_other  # benchmarks/versions.py


QUICK_ROWS = dict(n_train=1582, n_test=396, n_val=396)     # --quick: a quarter of Cornell's rows


def cornell_sized_problem(n_train=6326, n_test=1582, n_val=1582, d=4032, latent=32, seed=0):
    """Synthetic stand-in for Lenz's features (see module doc); returns dict of tensors
    (the keyword arguments of :func:`bnsae.training.train_model`)."""
    g = torch.Generator().manual_seed(seed)
    n = n_train + n_test + n_val
    A = torch.randn(latent, d, generator=g) / latent ** 0.5            # (k, D)
    z = torch.randn(n, latent, generator=g)                            # (n, k)
    w = torch.randn(latent, generator=g)
    logit = 3.0 * (z @ w) / w.norm() + 1.0 * (z[:, 0] * z[:, 1])
    y = (torch.rand(n, generator=g) < torch.sigmoid(3.0 * logit)).long()
    x = z @ A + 0.5 * torch.randn(n, d, generator=g)                   # (n, D)
    # mask: each case loses a random rectangle of pixels in every channel block + 5% random holes
    mask = (torch.rand(n, d, generator=g) > 0.05).float()
    pix = torch.arange(576)
    r, c = pix // 24, pix % 24
    r0 = torch.randint(0, 24, (n, 1), generator=g)
    c0 = torch.randint(0, 24, (n, 1), generator=g)
    hole = ((r[None] - r0).abs() < 4) & ((c[None] - c0).abs() < 6)     # (n, 576)
    mask *= (~hole).float().repeat(1, 7)
    x = x * mask
    s = slice(0, n_train), slice(n_train, n_train + n_test), slice(n_train + n_test, n)
    return {"x_train": x[s[0]], "mask_train": mask[s[0]], "y_train": y[s[0]],
            "x_test": x[s[1]], "y_test": y[s[1]], "x_val": x[s[2]], "y_val": y[s[2]]}


def training_flops(variant, res: training.TrainResult, n, d, h1, h2, n_test) -> float:
    st = res.stats
    mm = lambda a, b, c: 2.0 * a * b * c                               # noqa: E731
    per_eval = {
        "pretrain1": 5 * mm(n, d, h1),
        "pretrain2": 5 * mm(n, h1, h2),
        "softmax": 2 * mm(n, h2, 2),
        "finetune": 2 * mm(n, d, h1) + 3 * mm(n, h1, h2) + 3 * mm(n, h2, 2),
    }
    test_fwd = mm(n_test, d, h1) + mm(n_test, h1, h2)
    total = 0.0
    for stage, s in st.items():
        total += per_eval[stage] * s["evals"]
        if stage == "finetune":
            total += test_fwd * s["iters"]
    return total


def run(variant, data, train_cfg, prof):
    res = training.train_model(variant, **data, prof=prof, train=train_cfg, seed=0, progress=False)
    n, d = data["x_train"].shape
    fl = training_flops(variant, res, n, d, prof.sae.hidden, prof.bnsae.hidden, len(data["y_test"]))
    h = res.history
    sup = h[h.stage.isin(["softmax", "finetune"])]
    return res, fl, float(sup.val_acc.iloc[-1]), float(sup.test_acc.iloc[-1])


def finetune_sweep(lrs, variants=("sae-l1", "sae-reg", "sae+bnsae", "bnsae+bnsae"), epochs=15):
    """Validation accuracy after each fine-tuning epoch for each Adam lr (see module doc)."""
    from bnsae.data.splits import rectangle_split
    from bnsae.experiments import recognition as R
    from bnsae.features import prepare_inputs
    s = R.load_study(profile="paper", progress=False)
    tr, _ = s.split(0)
    a, b = rectangle_split(s.y[tr], 0.2, 100)
    fit, val = tr[a], tr[b]
    xtr, mtr, xva, _, _ = prepare_inputs(s.features.subset(fit), s.features.subset(val), s.prof.features)
    out = {}
    for v in variants:
        for lr in lrs:
            tc = replace(s.prof.train, adam_finetune_lr=lr, adam_finetune_epochs=epochs)
            res = training.algorithm1(v, training.TrainData(xtr, mtr, s.y[fit], x_val=xva, y_val=s.y[val]),
                                      replace(s.prof, train=tc), seed=0, progress=False)
            h = res.history
            out[f"{v} {lr:g}"] = {"softmax": float(h[h.stage == "softmax"].val_acc.iloc[-1]),
                                  "finetune": h[h.stage == "finetune"].val_acc.round(4).tolist()}
            print(v, lr, out[f"{v} {lr:g}"], flush=True)
    return out


def compare_versions(root, data, repeats: int, variant: str = "sae+bnsae") -> dict:
    """Algorithm 1 of this checkout against the one at ``root``, alternately (module doc)."""
    o = load_other(root, "training", "config")
    print(f"comparing with {o.root}")
    runs = {}

    def fit(lib, prof, tag):
        def call():
            runs[tag] = lib.train_model(variant, **data, prof=prof, seed=0, device="cpu", progress=False)
        return call
    r = alternate(fit(training, config.profile("paper"), "this"), fit(o.training, o.config.profile("paper"), "other"),
                  repeats)
    a, b = runs["this"].history, runs["other"].history
    same = a.shape == b.shape and bool(((a.select_dtypes("number") - b.select_dtypes("number")).abs()
                                        .fillna(0).to_numpy() <= 1e-6).all())
    print(f"{variant}: median {r['other_median']:.1f} s (other) vs {r['this_median']:.1f} s (this), "
          f"ratio {r['ratio']:.3f}, paired {r['geomean_ratio']:.3f} [{r['ratio_low']:.3f}, {r['ratio_high']:.3f}] "
          f"(wall time, {repeats} runs each, alternately); histories equal: {same}")
    return {"ratio_other_over_this": round(r["ratio"], 3), "paired_ratio": round(r["geomean_ratio"], 3),
            "paired_interval": [round(r["ratio_low"], 3), round(r["ratio_high"], 3)], "this_seconds": [round(v, 2) for v in r["this_seconds"]],
            "other_seconds": [round(v, 2) for v in r["other_seconds"]], "histories_equal": same}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a quarter of the rows (QUICK_ROWS), same networks and schedule")
    ap.add_argument("--compare-optimizers", action="store_true")
    ap.add_argument("--finetune-sweep", metavar="LRS", help="comma-separated Adam fine-tuning lrs")
    ap.add_argument("--compare-with", metavar="ROOT", help="another checkout, timed alternately with this one")
    ap.add_argument("--compare-repeats", type=int, default=3, help="runs of each checkout (--compare-with)")
    args = ap.parse_args()
    if args.finetune_sweep:
        print(json.dumps(finetune_sweep([float(v) for v in args.finetune_sweep.split(",")])))
        return
    torch.manual_seed(0)
    prof = config.profile("paper")
    data = cornell_sized_problem(**(QUICK_ROWS if args.quick else {}))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"optimizer {prof.train.optimizer}, data {tuple(data['x_train'].shape)} train "
          f"/ {tuple(data['x_test'].shape)} test (synthetic)")
    peak = matmul_peak_gflops()
    print(f"float32 torch.mm {PEAK_N}^2 peak: {peak:.1f} GFLOP/s")

    out = {}
    if args.compare_with:
        out["compare"] = compare_versions(args.compare_with, data, args.compare_repeats)
        out["matmul_peak_gflops"] = round(max(peak, matmul_peak_gflops()), 1)
        print(json.dumps(out))
        return
    if args.compare_optimizers:
        for opt in ("lbfgs", "adam"):
            tc = replace(prof.train, optimizer=opt)
            res, fl, va, te = run("sae+bnsae", data, tc, prof)
            print(f"compare sae+bnsae optimizer={opt}: {res.seconds:.1f} s, val acc {va:.4f}, "
                  f"test acc {te:.4f}, {fl / res.seconds / 1e9:.1f} GFLOP/s, stats {res.stats}")
            out[f"{opt}_val_acc"], out[f"{opt}_seconds"] = va, res.seconds

    total_fl = total_s = 0.0
    for variant in ("sae+bnsae", "bnsae+bnsae"):
        res, fl, va, te = run(variant, data, prof.train, prof)
        total_fl += fl
        total_s += res.seconds
        print(f"{variant}: {res.seconds:.1f} s, {fl / 1e12:.2f} TFLOP, {fl / res.seconds / 1e9:.1f} GFLOP/s, "
              f"val acc {va:.4f}, test acc {te:.4f}; stages {res.stats}")
        out[variant.replace("+", "_") + "_seconds"] = round(res.seconds, 2)
    peak = max(peak, matmul_peak_gflops())       # re-measure: take the better of the two
    gflops = total_fl / total_s / 1e9
    print(f"paper (Table III): sae+bnsae {PAPER_TABLE3['sae+bnsae'][1]:.0f} s, "
          f"bnsae+bnsae {PAPER_TABLE3['bnsae+bnsae'][1]:.0f} s (hardware not stated)")
    out.update({"gflops": round(gflops, 1), "matmul_peak_gflops": round(peak, 1),
                "efficiency": round(gflops / peak, 3)})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
