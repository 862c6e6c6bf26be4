"""Experiment layer: accuracy tables by hand, the BN-mask readouts and explorer, the report, the
lessons' set-up. The verdict sentences themselves: tests/test_paper.py."""

import numpy as np
import pandas as pd
import pytest
import torch

from bnsae.experiments import bn_mask
from bnsae.experiments.recognition import accuracy_table
from bnsae.models import build_model


def _model(seed=0, d=42):
    g = torch.Generator().manual_seed(seed)
    m = build_model("sae+bnsae", in_features=d, hidden=(12, 10), generator=g)
    x = torch.randn(64, d, generator=g)
    m.train()
    with torch.no_grad():                       # populate the BN running statistics
        for _ in range(20):
            m(x)
    m.eval()
    y = (x[:, 0] > 0).long()
    return m, x, y


def test_accuracy_table_by_hand():
    # 2 seeds x 4 rectangles; shape gets rectangle 3 wrong in seed 0 and rectangles 2, 3 in seed 1
    rows = []
    labels = [1, 0, 1, 0]
    shape = {0: [.9, .1, .8, .7], 1: [.9, .1, .2, .7]}
    net = {0: [.9, .4, .6, .3], 1: [.2, .4, .6, .3]}
    for seed in (0, 1):
        for i, lab in enumerate(labels):
            rows.append(dict(image_id=1, rect_index=i, label=lab, method="shape", seed=seed, score=shape[seed][i],
                             train_seconds=1.0))
            rows.append(dict(image_id=1, rect_index=i, label=lab, method="net", seed=seed, score=net[seed][i],
                             train_seconds=2.0))
    t = accuracy_table(pd.DataFrame(rows)).set_index("method")
    assert t.loc["shape", "accuracy_mean"] == pytest.approx((3 / 4 + 2 / 4) / 2)
    assert t.loc["net", "accuracies"] == [1.0, 0.75]
    assert t.loc["net", "accuracy_std"] == pytest.approx(0.125)
    # shape-hard: seed 0 -> {3}: net right (1.0); seed 1 -> {2, 3}: net right on both (1.0)
    assert t.loc["net", "shape_hard_accuracy_mean"] == pytest.approx(1.0)
    assert t.loc["shape", "shape_hard_accuracy_mean"] == 0.0
    assert t.loc["net", "train_seconds"] == 2.0


def test_mask_panels_follow_eqs_9_10():
    m, x, _ = _model()
    p = bn_mask.mask_panels(m, x, [0, 5])
    with torch.no_grad():
        h1 = m.layer1(x[[0, 5]])
        a = m.layer2.preactivation(h1)
        M = torch.sigmoid(m.layer2.bn(a))
    np.testing.assert_allclose(p["pre_mask"], a.numpy(), rtol=1e-6)
    np.testing.assert_allclose(p["mask"], M.numpy(), rtol=1e-6)
    np.testing.assert_allclose(p["masked"], (M * a).numpy(), rtol=1e-6)
    np.testing.assert_allclose(p["output"], m.hidden(x[[0, 5]])[1].detach().numpy(), rtol=1e-6)


def test_threshold_readouts():
    m, x, y = _model(1)
    taus = [0, .2, .4, .5, .6, .8, .95]
    curve = bn_mask.threshold_curve(m, x, y, taus=taus)
    with torch.no_grad():
        M = m.layer2.bn_mask(m.layer1(x))
    expected = [0.0] + [float((M < t).float().mean()) for t in taus[1:]]       # share of zeroed entries
    np.testing.assert_allclose(curve.sparsity, expected, atol=1e-7)
    assert curve.sparsity.iloc[-1] > curve.sparsity.iloc[1]
    plain = float((m.predict(x) == y).float().mean())
    assert curve.accuracy.iloc[0] == plain and curve.active_share.iloc[0] == 1.0
    # tau above every mask entry zeroes the mask: output sigm(0) = 0.5 for every unit
    p = bn_mask.mask_panels(m, x, [0], tau=0.999)
    assert (p["mask"] == 0).all() and np.allclose(p["output"], 0.5)


def test_layer2_activations_and_summary():
    m, x, _ = _model(2)
    a = bn_mask.layer2_activations(m, x, n_cases=30, seed=0)
    assert a.shape == (30, 10) and ((a > 0) & (a < 1)).all()
    s = bn_mask.sparsity_summary({"a": np.array([0.0, 0.01, 0.5, 1.0])}, 0.05).iloc[0]
    assert s["share_below_0.05"] == 0.5 and s.mean_activation == pytest.approx(0.3775)


def test_explorer_widget_driven_from_code():
    from bnsae.widgets import mask_threshold_explorer
    m, x, y = _model(3)
    ui = mask_threshold_explorer(m, x, y, cases=[0, 1], taus=[0, .5], show_plots=False)
    assert ui.result["tau"] == 0.0 and ui.result["active_share"] == 1.0
    ui.children[0].value = 0.6
    assert ui.result["tau"] == pytest.approx(0.6) and ui.result["active_share"] < 1.0
    ui.children[1].value = 1
    assert ui.result["case"] == 1


def test_report_verdicts(tmp_path):
    from bnsae import artifacts
    from bnsae.report import write_report
    import os
    os.environ[artifacts.OUT_ENV] = str(tmp_path)
    try:
        t1 = pd.DataFrame({"method": ["shape", "sae-reg", "sae+bnsae"], "accuracy_%": [80.0, 90.0, 89.0],
                           "std_%": [0.5, 0.5, 0.5], "shape_hard_accuracy_%": [0, 60.0, 58.0],
                           "paper_%": [np.nan, 93.7, 95.51]})
        t1["difference_pp"] = t1["accuracy_%"] - t1["paper_%"]
        artifacts.save_table(t1, "table1_recognition")
        artifacts.save_facts("fig7", {"threshold": 0.05, "share_below_sae": 0.2, "share_below_bnsae": 0.6,
                                      "bnsae_sparser": True})
    finally:
        os.environ.pop(artifacts.OUT_ENV)
    facts = {"data": "x", "profile": "ci", "load_report": {k: 1 for k in
             ("images", "objects", "positive", "negative", "dropped_nan", "no_depth", "empty_files")},
             "split": "s", "seeds": [0], "versions": {"torch": "t"}, "bnsae": "0", "device": "cpu",
             "threads": 2, "cpu": "x", "wall_seconds": 1.0, "steps": [{"step": "07_recognition", "seconds": 1.0}]}
    text = write_report(tmp_path, facts).read_text()
    assert "1.00 points **behind**" in text and "does not reproduce" in text
    assert "BN-SAE 60.0%" in text and "reproduces." in text
    assert "| sae+bnsae | 89.00 |" in text
    assert "Table III was not computed" in text


def test_report_claims_table_per_reading(tmp_path):
    from bnsae import artifacts
    from bnsae.experiments import claims as C
    from bnsae.report import claims_section
    import os
    os.environ[artifacts.OUT_ENV] = str(tmp_path)
    try:
        sig = {"estimate": 2.0, "low": 0.5, "high": 3.5, "share_claimed_side": 0.99, "reference": 0.0,
               "direction": 1, "unit": "points", "verdict": C.verdict(2.0, 0.5, 3.5)}
        flat = dict(sig, low=-1.0, verdict=C.verdict(2.0, -1.0, 3.5))
        artifacts.save_facts("claims_table1", {"paper split": {"literal": {"table1_gain": flat},
                                                               "gate": {"table1_gain": sig}}})
        artifacts.save_table(pd.DataFrame({"object": ["a", "b"], "sae+bnsae": [40.0, 30.0],
                                           "sae-reg": [20.0, 35.0]}), "table2_iou")
    finally:
        os.environ.pop(artifacts.OUT_ENV)
    text = claims_section(tmp_path)
    row = next(line for line in text.splitlines() if line.startswith("| Table I gain"))
    assert "+2.00 [-1.00, +3.50], 99% > 0: same direction, not significant" in row
    assert "+2.00 [+0.50, +3.50], 99% > 0: reproduces" in row
    t2 = next(line for line in text.splitlines() if line.startswith("| Table II:"))
    assert "1 of 2 objects" in t2 and "not run (detection scores the literal reading)" in t2
    assert "- `gate`: reproduces Table I gain." in text
    assert "- `literal`: reproduces none; same direction, not significant: Table I gain." in text


def test_baseline_without_any_input_is_unavailable(monkeypatch):
    # jiang+fpfh on a root without point clouds: no row has input, so the method is reported
    # "not available" (MethodUnavailable, turned into a table row by predictions), not a crash
    from types import SimpleNamespace
    from bnsae import config
    from bnsae.experiments import recognition as R
    study = SimpleNamespace(y=np.array([0, 1] * 5), prof=config.profile("ci"))
    monkeypatch.setattr(R, "_baseline_matrix", lambda s, name, progress: (np.zeros((10, 3)), np.zeros(10, bool)))
    with pytest.raises(R.MethodUnavailable, match="training rectangles have jiang\\+fpfh inputs"):
        R.score_method(study, "jiang+fpfh", np.arange(6), np.arange(6, 10), seed=0, progress=False)


def test_lesson_setup_loads_the_study_and_says_what_it_is(monkeypatch, capsys, tmp_path):
    from types import SimpleNamespace
    from bnsae import config, lesson
    seen = {}

    def fake_load_study(root, prof, progress=True):
        seen.update(root=root, prof=prof, progress=progress)
        return SimpleNamespace(root=tmp_path, prof=prof, y=np.array([1, 0, 1]), features=SimpleNamespace(skipped=2))

    monkeypatch.setattr(lesson, "load_study", fake_load_study)
    study = lesson.setup("ci", tmp_path)
    assert seen == {"root": tmp_path, "prof": config.profile("ci"), "progress": True} and study.prof.name == "ci"
    assert capsys.readouterr().out.splitlines() == [
        f"profile ci; data: Cornell-format data at {tmp_path}",
        "3 rectangles with features (2 positive), 2 images without depth skipped"]
    assert lesson.setup(config.profile("ci"), None).prof is config.profile("ci")     # a Profile passes as is
