"""The CLI end to end on a synthetic dataset, run as `python -m vlaconf.confidence.cli`."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from vlaconf.confidence import checkpoint


def _cli(*args: str, cwd) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vlaconf.confidence.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    for args in (
        ("synth", "--out", "demos", "--demos", "--episodes", "24", "--seed", "1",
         "--visual-dim", "12", "--language-dim", "6"),
        ("synth", "--out", "roll", "--episodes", "60", "--failure-rate", "0.4", "--seed", "2",
         "--visual-dim", "12", "--language-dim", "6", "--task-weights", "2,1"),
        ("train", "--demos", "demos", "--out", "est.safetensors", "--steps", "150"),
        ("calibrate", "--rollouts", "roll", "--estimator", "est.safetensors"),
        ("evaluate", "--rollouts", "roll", "--estimator", "est.safetensors", "--baselines", "all",
         "--demos", "demos", "--out", "report", "--seeds", "2", "--calib-fraction", "0.2"),
    ):
        r = _cli(*args, cwd=d)
        assert r.returncode == 0, (args, r.stderr)
    return d


def test_calibrate_writes_the_maps(workdir) -> None:
    ck = checkpoint.load(workdir / "est.safetensors")
    assert ck.calibration.pre is not None and ck.calibration.online is not None
    assert ck.calibration.online.a >= 0 and ck.calibration.aggregate == "max"


def test_report_holds_the_json_numbers(workdir) -> None:
    results = json.loads((workdir / "report/results.json").read_text())
    md = (workdir / "report/report.md").read_text()
    names = list(results["methods"])
    assert names[:2] == ["VLAConf", "VLAConf-NoStep"] and "pca-kmeans" in names
    rows: dict[str, str] = {}
    for line in md.splitlines():  # first table: Table I (the second repeats the names)
        if line.startswith("| "):
            rows.setdefault(line.split("|")[1].strip(), line)
    for name, res in results["methods"].items():
        cells = [c.strip() for c in rows[name].split("|")[2:-1]]
        expected = [f"{res[p][k]['mean']:.4f}" for p in ("pre", "progress50", "causal")
                    for k in ("ece_w10", "brier", "nll", "failure_auroc")]
        assert [c.split(" ")[0] for c in cells[:12]] == expected
        assert cells[12] == f"{res['inference_us_per_step']:.1f}"
        assert len(res["causal"]["brier"]["values"]) == 2
    assert "10 equal-width bins" in md and "12 eq-mass" in md
    for proto in ("pre", "progress50", "causal"):
        assert (workdir / f"report/reliability_{proto}.png").stat().st_size > 1000


def test_inspect_and_bad_input(workdir, tmp_path) -> None:
    r = _cli("inspect", "est.safetensors", cwd=workdir)
    assert r.returncode == 0 and json.loads(r.stdout)["format"] == "vlaconf-estimator"
    (tmp_path / "empty").mkdir()
    r = _cli("train", "--demos", str(tmp_path / "empty"), "--out", "x.safetensors", cwd=workdir)
    assert r.returncode == 2 and "meta/info.json is missing" in r.stderr
    r = _cli("evaluate", "--rollouts", "roll", "--estimator", "nope.safetensors", "--out", "r",
             cwd=workdir)
    assert r.returncode == 2 and re.search("nope.safetensors", r.stderr)


def test_alive_window_fits_every_scored_step_and_t_min_the_causal_prefix(workdir) -> None:
    import numpy as np

    from vlaconf.confidence import baselines, dataset
    from vlaconf.confidence.calibrate import fit_platt
    from vlaconf.confidence.cli import calibrate_checkpoint
    from vlaconf.confidence.protocols import shortest_by_task

    ck = checkpoint.load(workdir / "est.safetensors")
    roll = dataset.read(workdir / "roll")
    scores = [baselines.CFNScore(ck, "v").scores(e) for e in roll]
    y = np.asarray([e.success for e in roll], dtype=np.float64)
    t_min = shortest_by_task(roll)
    for window, ends in (("alive", [len(s) - 1 for s in scores]), ("t_min", [t_min[e.task] for e in roll])):
        u = [np.maximum.accumulate(s[:n]) for s, n in zip(scores, ends, strict=True)]
        labels = np.concatenate([np.full(len(a), v) for a, v in zip(u, y, strict=True)])
        want = fit_platt(np.concatenate(u), labels, np.concatenate([np.full(len(a), 1 / len(a)) for a in u]))
        got = calibrate_checkpoint(ck, roll, "max", window).calibration.online
        assert got is not None
        assert (got.a, got.b) == pytest.approx((want.a, want.b), rel=1e-6, abs=1e-9)
    with pytest.raises(ValueError, match="window"):
        calibrate_checkpoint(ck, roll, "max", "all")
