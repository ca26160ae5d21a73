"""tau from labelled rollouts: outcome-stratified split, calibration, the two rules, the config."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import torch

from vlaconf.confidence.checkpoint import load as load_ckpt
from vlaconf.confidence.checkpoint import save as save_ckpt
from vlaconf.confidence.config import HeadConfig, TrainConfig
from vlaconf.confidence.episodes import Episode, step_samples
from vlaconf.confidence.estimator import Estimator
from vlaconf.confidence.synth import SynthConfig, generate
from vlaconf.confidence.train import train
from vlaconf.runtime.assist_tau import choose_tau, episode_minima, main, online_p
from vlaconf.runtime.dataset_schema import base_schema, policy_feature_columns
from vlaconf.runtime.dataset_writer import DatasetWriter
from vlaconf.supervisor.config import load_supervisor_config

DIMS = {"visual_dim": 16, "language_dim": 8}
torch.set_num_threads(1)  # at import: the module fixture trains before any function fixture


def write_runtime(root: Path, episodes: Sequence[Episode]) -> None:
    """Episodes with features in the recorder's own format (what `--record` writes)."""
    schema = base_schema().with_columns(*policy_feature_columns(16, 8))
    with DatasetWriter(root, schema=schema, fps=15, robot_type="fr3") as w:
        for seed, e in enumerate(episodes):
            w.start_episode(task=e.task, instruction="put the cup down", seed=100 + seed)
            for t in range(e.length):
                w.add_step({"observation.state": e.proprio[t], "action": np.zeros(8, np.float32),
                            "elapsed_s": t / 15.0, "command_source": "policy",
                            "cycle_time_ms": 1.0, "starved": False, "intervention": False,
                            "features.visual": e.visual[t], "features.language": e.language[t],
                            "features.origin": t})
            fs = None if e.first_success_step is None else e.first_success_step - 1
            w.end_episode(success=e.success, first_success_step=fs)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("tau")
    demos, _ = generate(SynthConfig(episodes=24, failure_rate=0.0, tasks=1, seed=1, **DIMS))
    head = HeadConfig(proprio_dim=8, mix_hidden=32, feature_dim=32, proj_dim=32, head_hidden=32,
                      cond_hidden=32, **DIMS)
    save_ckpt(train(step_samples(demos), head, TrainConfig(steps=200), progress=False),
              root / "est.safetensors")
    rollouts, _ = generate(SynthConfig(episodes=40, failure_rate=0.4, tasks=1, seed=2, **DIMS))
    write_runtime(root / "roll", rollouts)
    return root, root / "roll"


def _run(root: Path, roll: Path, *rule: str) -> int:
    return main(["--rollouts", str(roll), "--estimator", str(root / "est.safetensors"),
                 "--out-estimator", str(root / "cal.safetensors"),
                 "--out-config", str(root / "sup.yaml"), "--split-json", str(root / "split.json"),
                 *rule])


def test_help_rate_rule_writes_a_valid_config_and_a_disjoint_split(setup: tuple[Path, Path]) -> None:
    root, roll = setup
    assert _run(root, roll, "--help-rate", "0.2") == 0
    cfg = load_supervisor_config(root / "sup.yaml")
    assert cfg.trigger.tau != load_supervisor_config().trigger.tau
    assert cfg.safety == load_supervisor_config().safety  # only tau changes
    split = json.loads((root / "split.json").read_text())
    assert sorted(split["calibration"] + split["test"]) == list(range(100, 140))
    est = Estimator(load_ckpt(root / "cal.safetensors"))
    assert est.checkpoint.calibration.online is not None
    from vlaconf.confidence.dataset import read

    eps = read(roll)
    calib = [eps[s - 100] for s in split["calibration"]]
    minima = episode_minima(est, calib)
    assert float(np.mean(minima < cfg.trigger.tau)) <= 0.2  # at most the target rate triggers
    # The replay is the online estimator itself: p is non-increasing under max aggregation.
    p = online_p(est, calib[0])
    assert len(p) == calib[0].length - 1 and (np.diff(p) <= 1e-12).all()


def test_conformal_rule_bounds_false_alarms_on_calibration_successes(setup: tuple[Path, Path]) -> None:
    root, roll = setup
    assert _run(root, roll, "--false-alarm", "0.25", "--calib-fraction", "0.6") == 0
    tau = load_supervisor_config(root / "sup.yaml").trigger.tau
    split = json.loads((root / "split.json").read_text())
    from vlaconf.confidence.dataset import read

    eps = read(roll)
    calib = [eps[s - 100] for s in split["calibration"]]
    ok = np.array([e.success for e in calib])
    minima = episode_minima(Estimator(load_ckpt(root / "cal.safetensors")), calib)
    assert float(np.mean(minima[ok] < tau)) <= 0.25


def test_choose_tau_and_bad_input(setup: tuple[Path, Path], tmp_path: Path) -> None:
    m = np.array([0.1, 0.2, 0.3, 0.9])
    c = choose_tau(m, np.array([False, False, True, True]), help_rate=0.5)
    assert c.tau == 0.3 and c.predicted_help_rate == 0.5
    with pytest.raises(ValueError, match="exactly one"):
        choose_tau(m, m > 0, help_rate=0.1, false_alarm=0.1)
    with pytest.raises(ValueError, match="successful"):
        choose_tau(m, m > 1, false_alarm=0.1)
    root, _ = setup
    demos, _ = generate(SynthConfig(episodes=4, failure_rate=0.0, tasks=1, seed=3, **DIMS))
    write_runtime(tmp_path / "all_ok", demos)
    assert _run(root, tmp_path / "all_ok", "--help-rate", "0.1") == 2  # no failures to calibrate on
    assert _run(root, tmp_path / "missing", "--help-rate", "0.1") == 2
