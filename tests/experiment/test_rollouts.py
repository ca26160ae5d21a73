"""The study's rollouts: lockstep episodes repeat exactly, and a live trigger alerts at the
step its replayed passive scores say (the premise of running help steps, experiment/rollouts.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlaconf.confidence import checkpoint
from vlaconf.confidence.cli import calibrate_checkpoint
from vlaconf.confidence.config import HeadConfig, TrainConfig
from vlaconf.confidence.episodes import dims, step_samples
from vlaconf.confidence.train import train
from vlaconf.experiment.rollouts import Block, run_block, split_blocks
from vlaconf.runtime.assist_tau import online_p
from vlaconf.runtime.features import TapDims, load_estimator
from vlaconf.runtime.sources import EstimatorConfidence

pytestmark = pytest.mark.slow
NOISE = 0.012  # the cup's study noise: some seeds fail


def _passive(seeds: tuple[int, ...], noise: float = NOISE) -> list:
    return run_block(Block(task="cup_on_table", suite="standard", mode="passive", seeds=seeds,
                           noise_rad=noise))


def test_passive_episodes_repeat_exactly() -> None:
    a, b = _passive((100, 101)), _passive((100, 101))
    for x, y in zip(a, b, strict=True):
        assert (x.success, x.steps) == (y.success, y.steps)
        assert x.episode is not None and y.episode is not None
        np.testing.assert_array_equal(x.episode.proprio, y.episode.proprio)
        np.testing.assert_array_equal(x.episode.visual, y.episode.visual)
        assert x.episode.uid == "cup_on_table/standard/100" or x.seed == 101


def test_live_vlaconf_trigger_alerts_at_the_replayed_help_step(tmp_path: Path) -> None:
    demos = [r.episode for r in _passive((1000, 1001, 1002), noise=0.0) if r.success]
    rolls = [r.episode for r in _passive(tuple(range(100, 106)))]
    dv, dl, dp = dims(demos)
    ck = train(step_samples(demos), HeadConfig(visual_dim=dv, language_dim=dl, proprio_dim=dp),
               TrainConfig(steps=150), progress=False)
    path = tmp_path / "est.safetensors"
    checkpoint.save(calibrate_checkpoint(ck, rolls, "max", window="alive"), path)
    est = load_estimator(path, TapDims(visual=dv, language=dl))
    p = [online_p(est, e)[1:] for e in rolls]  # rows the supervisor acts on (min_step 1)
    tau = float(np.median([x.min() for x in p]))
    fired = [(e, 1 + int(np.flatnonzero(x < tau)[0])) for e, x in zip(rolls, p, strict=True)
             if (x < tau).any()]
    assert fired, "the median tau must fire on some episode"
    ep, step = fired[0]
    seed = int(ep.uid.rsplit("/", 1)[1])
    live = run_block(Block(task="cup_on_table", suite="standard", mode="assisted", seeds=(seed,),
                           noise_rad=NOISE, help_steps=(0,)),
                     source=EstimatorConfidence(load_estimator(path, TapDims(visual=dv, language=dl))),
                     tau=tau)[0]
    replay = run_block(Block(task="cup_on_table", suite="standard", mode="assisted", seeds=(seed,),
                             noise_rad=NOISE, help_steps=(step,)))[0]
    assert live.alert_step == step == replay.alert_step
    assert replay.handoffs == 1 and 0 < replay.teleop_steps <= 32


def test_blocks_split_seeds_and_help_steps_together() -> None:
    b = Block(task="t", suite="s", mode="assisted", seeds=(1, 2, 3), noise_rad=0.0,
              help_steps=(5, 6, 7))
    parts = split_blocks(b, 2)
    assert [p.seeds for p in parts] == [(1, 2), (3,)]
    assert [p.help_steps for p in parts] == [(5, 6), (7,)]


def test_builtin_vla_demos_and_rollouts_carry_its_token_features(tmp_path: Path) -> None:
    from vlaconf.drivers.description import load_robot
    from vlaconf.policies.vla_checkpoint import save
    from vlaconf.tests.policies.test_vla_policy import tiny_checkpoint

    ck = tiny_checkpoint()
    # A small box around home: random weights cannot command a wild motion.
    home = np.asarray(load_robot("fr3").home, np.float32)
    ck.norm.action_low[:7], ck.norm.action_high[:7] = home - 0.05, home + 0.05
    path = tmp_path / "vla.safetensors"
    save(ck, path)
    kw = {"task": "cup_on_table", "suite": "standard", "noise_rad": 0.0, "policy": "builtin",
          "checkpoint": str(path)}
    (demo,) = run_block(Block(mode="demo", seeds=(1000,), **kw))  # type: ignore[arg-type]
    (roll,) = run_block(Block(mode="passive", seeds=(100,), **kw))  # type: ignore[arg-type]
    assert demo.success and not roll.success  # the expert acts in a demo, the VLA in a rollout
    d = ck.model.cfg.d_model
    for run in (demo, roll):
        assert run.episode is not None
        n = len(run.episode.proprio)
        assert n >= run.steps and run.episode.visual.shape == run.episode.language.shape == (n, d)
    # The same trunk on other observations: the features tell demo from rollout.
    assert not np.allclose(demo.episode.visual[-1], roll.episode.visual[-1])  # type: ignore[union-attr]
