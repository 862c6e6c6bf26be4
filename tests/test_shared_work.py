"""Work shared between methods, detectors and notebooks gives what each computes alone.

The detection experiment searches each held-out image once for every (method, detector)
(bnsae.detection.detect_many), trains the search-trained evaluators of a fold's methods together
(bnsae.mining.train_search_evaluators) and reads its labelled-rectangle evaluators from the
recognition cross-validation's cache entries where the folds are the same."""
import dataclasses

import numpy as np
import pandas as pd

from bnsae import config, mining
from bnsae.data.cornell import load_dataset

COLS = ["image_id", "fold", "correct", "top5", "oracle", "best_iou", "n_candidates", "first_correct_rank"]


def _fresh_home(monkeypatch, tmp_path, name):
    home = tmp_path / name
    monkeypatch.setenv(config.HOME_ENV, str(home))
    return home


def test_detection_pairs_together_are_each_pair_alone(synth_root, tmp_path, monkeypatch, one_torch_thread):
    from bnsae.experiments.detection import detection_accuracies, detection_accuracy
    ds = load_dataset(synth_root)
    pairs = [("sae-reg", "mined"), ("sae+bnsae", "mined"), ("sae-reg", "paper")]
    _fresh_home(monkeypatch, tmp_path, "together")
    together = detection_accuracies(ds, pairs, folds=2, split="object", images_per_fold=2)
    for p in pairs:
        _fresh_home(monkeypatch, tmp_path, f"alone-{p[0]}-{p[1]}")
        per_image, summary = detection_accuracy(ds, p[0], folds=2, split="object", images_per_fold=2, detector=p[1])
        got, got_summary = together[p]
        assert len(per_image) == 4 and list(got["method"].unique()) == [p[0]]
        assert list(got["detector"].unique()) == [p[1]]
        pd.testing.assert_frame_equal(got[COLS], per_image[COLS])
        assert got["top"].tolist() == per_image["top"].tolist()
        np.testing.assert_allclose(got["score"], per_image["score"], rtol=1e-6)
        assert got_summary == summary


def test_search_evaluators_trained_together_are_each_trained_alone(synth_root, tmp_path, monkeypatch,
                                                                   one_torch_thread):
    ds = load_dataset(synth_root)
    ci = config.profile("ci")
    prof = dataclasses.replace(ci, mining=dataclasses.replace(ci.mining, max_images=4, rounds=2))
    usable = [r.image_id for r in ds.records if len(r.pos) and r.has_depth]
    train_ids, probe = usable[:-2], ds.record(usable[-1])
    rgb, depth = ds.load_rgb(probe), ds.load_depth(probe)
    methods = ["sae-reg", "sae+bnsae"]
    _fresh_home(monkeypatch, tmp_path, "together")
    together = mining.train_search_evaluators(ds, train_ids, methods, prof, seed=0, device="cpu")
    for m, (ev, stats) in zip(methods, together):
        _fresh_home(monkeypatch, tmp_path, f"alone-{m}")
        ev1, stats1 = mining.train_search_evaluator(ds, train_ids, m, prof, seed=0, device="cpu")
        assert stats["rows"] == stats1["rows"] and stats["images_mined"] == stats1["images_mined"] == 4
        assert "hard-negative-2" in stats["rows"]
        np.testing.assert_allclose(ev.margin(rgb, depth, probe.pos), ev1.margin(rgb, depth, probe.pos),
                                   rtol=1e-5, atol=1e-6)


def test_search_evaluators_cached_trains_only_the_missing(synth_root, monkeypatch, one_torch_thread):
    ds = load_dataset(synth_root)
    ci = config.profile("ci")
    prof = dataclasses.replace(ci, mining=dataclasses.replace(ci.mining, max_images=3, rounds=0))
    train_ids = [r.image_id for r in ds.records if len(r.pos) and r.has_depth][:-2]
    calls = []
    real = mining.train_search_evaluators
    monkeypatch.setattr(mining, "train_search_evaluators",
                        lambda d, ids, ms, *a, **k: calls.append(list(ms)) or real(d, ids, ms, *a, **k))
    key = {"test": "shared"}
    mining.search_evaluator_cached(ds, train_ids, "sae-reg", prof, seed=0, device="cpu", key=key)
    got = mining.search_evaluators_cached(ds, train_ids, ["sae-reg", "sae+bnsae", "sae-l1"], prof, seed=0,
                                          device="cpu", key=key)
    assert calls == [["sae-reg"], ["sae+bnsae", "sae-l1"]] and len(got) == 3
    mining.search_evaluators_cached(ds, train_ids, ["sae-l1", "sae+bnsae"], prof, seed=0, device="cpu", key=key)
    assert len(calls) == 2                                 # all three read from the cache


def test_paper_evaluator_is_the_cross_validation_fold_network(synth_root, tmp_path, monkeypatch):
    from bnsae.experiments import recognition
    from bnsae.experiments.detection import fold_evaluator, fold_setup
    _fresh_home(monkeypatch, tmp_path, "cv")
    ds = load_dataset(synth_root)
    prof = config.profile("ci")
    _, _, _, row_fold = fold_setup(ds, 2, "image", prof)
    assert (row_fold >= 0).all()                           # every image has a positive: the folds coincide
    study = recognition.load_study(synth_root, prof, progress=False)
    cv = recognition.cross_validation_predictions(study, ["sae-reg"], 2, "image", 0, progress=False)
    models = config.cache_dir() / "models"
    before = sorted(models.glob("*.pt"))
    _, held_out = fold_evaluator(ds, "sae-reg", fold=0, folds=2, split="image", prof=prof, detector="paper")
    assert sorted(models.glob("*.pt")) == before           # no network trained: the fold's own, from the cache
    assert set(cv.loc[(cv.method == "sae-reg") & (cv.seed == 0), "image_id"]) == set(held_out.tolist())
    fold_evaluator(ds, "sae-reg", fold=0, folds=2, split="object", prof=prof, detector="paper")
    assert len(sorted(models.glob("*.pt"))) == len(before) + 1     # object-wise folds: a network of its own


def test_cross_validation_filled_in_two_processes_is_the_serial_one(synth_root, tmp_path, monkeypatch):
    """The calibration's many small trainings run two at a time (recognition.fill_cross_validation):
    every prediction is the one the serial pass computes, and that pass then trains nothing."""
    from bnsae.experiments import calibration, recognition
    prof = config.profile("ci")
    cal = dataclasses.replace(config.calibration(prof), folds=2)
    _fresh_home(monkeypatch, tmp_path, "serial")
    study = calibration.study_of(synth_root, prof)
    serial = calibration._averaged_recognition([(study, 0), (study, 1)], ("sae-reg",), cal, False)
    assert recognition.fill_cross_validation([(study, "sae-reg", 2, "image", 0)], workers=2) == 0   # cached
    _fresh_home(monkeypatch, tmp_path, "parallel")
    study = calibration.study_of(synth_root, prof)
    tasks = [(study, "sae-reg", 2, "image", s) for s in (0, 1)]
    assert recognition.fill_cross_validation(tasks, workers=1) == 0          # one worker: the caller's pass
    assert recognition.fill_cross_validation(tasks, workers=2) == 2
    trained = []
    real = recognition.score_method
    monkeypatch.setattr(recognition, "score_method", lambda *a, **k: trained.append(a[1]) or real(*a, **k))
    parallel = calibration._averaged_recognition([(study, 0), (study, 1)], ("sae-reg",), cal, False)
    assert "sae-reg" not in trained                                          # read from the cache
    pd.testing.assert_frame_equal(parallel, serial)


def test_twin_statistics_are_read_back_until_the_twin_changes(synth_root, tmp_path, monkeypatch):
    """calibration.twin_statistics: a second run reads the twin's table back exactly, measuring
    nothing; rewriting one of the twin's files (its fingerprint) measures again."""
    import shutil
    from bnsae.experiments import calibration
    prof = config.profile("ci")
    _fresh_home(monkeypatch, tmp_path, "twin")
    twin = shutil.copytree(synth_root, tmp_path / "twin-root")
    first = calibration.twin_statistics(twin, 6, prof, networks=())
    assert first.attrs["recognition"].endswith("samples of 6 images, averaged") and first.attrs["images"] == 16
    real = calibration.statistics
    calls = []
    monkeypatch.setattr(calibration, "statistics", lambda *a, **k: calls.append(a) or real(*a, **k))
    again = calibration.twin_statistics(twin, 6, prof, networks=())
    assert calls == []
    pd.testing.assert_frame_equal(again, first)
    assert again.attrs["plates_on_by_object"] == first.attrs["plates_on_by_object"]
    assert len(calibration.twin_statistics(twin, 8, prof, networks=())) == len(first) and len(calls) == 1
    z = next(twin.rglob("*cpos.txt"))
    z.write_text(z.read_text() + "\n")
    calibration.twin_statistics(twin, 6, prof, networks=())
    assert len(calls) == 2
