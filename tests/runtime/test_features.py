"""Features for the estimator: the chunk schedule, offline extraction from a recording, the live
tap a recording stores, and an assisted lockstep episode on a VLAConf estimator (tiny random VLA)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from vlaconf.confidence import dataset as est_dataset
from vlaconf.confidence.checkpoint import save as save_estimator
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import pool
from vlaconf.confidence.train import StepSamples, train
from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import save
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.dataset_reader import DatasetReader
from vlaconf.runtime.dataset_schema import VideoKey, base_schema
from vlaconf.runtime.dataset_writer import DatasetWriter
from vlaconf.runtime.features import (
    LatestTap,
    TapDims,
    chunk_origins,
    extract,
    load_estimator,
    main,
    tap_dims,
)
from vlaconf.tests.policies.test_vla_policy import INSTRUCTION, tiny_checkpoint

SCENE = "observation.images.scene"
LOOP = LoopConfig()
SHORT = "put the cup"  # 3 of the tiny VLA's 6 word slots: the mask matters


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture()
def vla(tmp_path: Path) -> Path:
    path = tmp_path / "vla.safetensors"
    save(tiny_checkpoint(), path)
    return path


def test_chunk_origins_replay_the_lockstep_schedule() -> None:
    # First chunk installed at once; then requested 3 steps before 8 rows run out and
    # installed 2 steps later: origins 0, 5, 10, 15 installed at 0, 7, 12, 17.
    o = chunk_origins(21, loop=LOOP, chunk=16)
    assert o.tolist() == [0] * 7 + [5] * 5 + [10] * 5 + [15] * 4
    # The judged last row schedules nothing: a chunk due there is not installed.
    assert chunk_origins(18, loop=LOOP, chunk=16)[-1] == 10
    assert chunk_origins(18, loop=LOOP, chunk=16, judged_last=False)[-1] == 15
    assert chunk_origins(1, loop=LOOP, chunk=16).tolist() == [0]
    # Slower inference: lead 5 steps, so the second request comes at step 3 (installed at 7)
    # and the third at 7, as soon as the second is installed (installed at 11).
    slow = LoopConfig(lockstep_inference_steps=4)
    assert chunk_origins(12, loop=slow, chunk=16, judged_last=False).tolist() == [0] * 7 + [3] * 4 + [7]
    with pytest.raises(ValueError, match="length"):
        chunk_origins(0, loop=LOOP, chunk=16)


def _record_tiny(root: Path, lengths: list[int], success: list[bool]) -> None:
    """A recording in the project's layout with random 320x180 scene frames."""
    rng = np.random.default_rng(0)
    with DatasetWriter(root, schema=base_schema(), fps=15, robot_type="fr3",
                       video_keys=(VideoKey(name=SCENE, height=180, width=320),)) as w:
        for n, ok in zip(lengths, success, strict=True):
            w.start_episode(task="cup_on_table", instruction=SHORT, seed=n,
                            extra={"reason": "success" if ok else "time_limit"})
            for i in range(n):
                w.add_step({"observation.state": np.r_[np.linspace(-0.2, 0.2, 7) + 0.01 * i, 0.08],
                            "action": np.zeros(8, np.float32), "elapsed_s": i / 15.0,
                            "command_source": "policy", "cycle_time_ms": 1.0, "starved": False,
                            "intervention": False},
                           frames={SCENE: rng.integers(0, 255, (180, 320, 3), dtype=np.uint8)})
            w.end_episode(success=ok, first_success_step=n - 1 if ok else None)


def _online_tap(vla: Path, frame: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What `BuiltinVLA.infer` gives for this frame and state, pooled like the estimator pools."""
    policy = BuiltinVLA(vla, flow_steps=2)
    policy.reset(instruction=SHORT, seed=0)
    obs = Observation(q=state[:7].astype(np.float64), dq=np.zeros(7), gripper_width=float(state[7]),
                      gripper_command=0.0, instruction=SHORT, step=0, timestamp=0.0,
                      images={"scene": frame})
    tap = policy.infer(obs).features
    return (pool(tap.visual, tap.visual_mask, 32, "visual"),
            pool(tap.language, tap.language_mask, 32, "language"))


def test_extraction_writes_what_the_estimator_reads(tmp_path: Path, vla: Path) -> None:
    _record_tiny(tmp_path / "rec", [14, 9], [True, False])
    summary = extract(vla, tmp_path / "rec", tmp_path / "feat", batch=2, progress=False)
    # Only installed chunks cost a trunk pass: origins 0, 5, 10 and 0, 5.
    assert (summary.episodes, summary.steps, summary.trunk_passes) == (2, 23, 5)
    eps = est_dataset.read(tmp_path / "feat")
    assert [e.length for e in eps] == [14, 9]
    assert [e.success for e in eps] == [True, False]
    assert [e.first_success_step for e in eps] == [14, None]  # frame 13, 1-based
    assert eps[0].visual.shape == (14, 32) and eps[0].language.shape == (14, 32)
    src = DatasetReader(tmp_path / "rec")
    state = src.read_steps(0)["observation.state"]
    np.testing.assert_array_equal(eps[0].proprio, state)  # proprio: each step's own state
    out = DatasetReader(tmp_path / "feat")
    cols = out.read_steps(0)
    assert cols["features.origin"].tolist() == chunk_origins(14, loop=LOOP, chunk=16).tolist()
    assert out.episodes[0].extra["features"]["schedule"] == "chunk"
    assert out.episodes[0].extra["uid"] != out.episodes[1].extra["uid"]
    # Equality with the online tap: step 9 runs on the chunk of step 5, i.e. on frame 5 and
    # state 5 as BuiltinVLA.infer sees them (from the decoded video).
    frames = src.read_frames(0, SCENE)
    v, la = _online_tap(vla, frames[5], state[5])
    np.testing.assert_allclose(eps[0].visual[9], v, atol=1e-5)
    np.testing.assert_allclose(eps[0].language[9], la, atol=1e-5)
    np.testing.assert_array_equal(eps[0].visual[7], eps[0].visual[11])  # one chunk, one tap
    assert not np.allclose(eps[0].visual[6], eps[0].visual[7])
    # The language mask is applied: padding words are left out of the mean.
    policy = BuiltinVLA(vla, flow_steps=2)
    policy.reset(instruction=SHORT, seed=0)
    obs = Observation(q=state[0, :7].astype(np.float64), dq=np.zeros(7),
                      gripper_width=float(state[0, 7]), gripper_command=0.0,
                      instruction=SHORT, step=0, timestamp=0.0, images={"scene": frames[0]})
    tap = policy.infer(obs).features
    assert tap.language is not None and tap.language_mask is not None
    assert tap.language_mask.tolist() == [True] * 3 + [False] * 3
    np.testing.assert_allclose(eps[0].language[0], tap.language[tap.language_mask].mean(0), atol=1e-5)
    assert not np.allclose(eps[0].language[0], tap.language.mean(0), atol=1e-4)


def test_step_schedule_and_errors(tmp_path: Path, vla: Path) -> None:
    _record_tiny(tmp_path / "rec", [6], [True])
    s = extract(vla, tmp_path / "rec", tmp_path / "feat", schedule="step", progress=False)
    assert s.trunk_passes == 6
    assert DatasetReader(tmp_path / "feat").read_steps(0)["features.origin"].tolist() == list(range(6))
    with pytest.raises(ValueError, match="schedule"):
        extract(vla, tmp_path / "rec", tmp_path / "x", schedule="often")
    assert main(["--policy", str(vla), "--dataset", str(tmp_path / "rec"),
                 "--out", str(tmp_path / "feat")]) == 2  # never overwrites a dataset
    assert main(["--policy", str(tmp_path / "none.safetensors"), "--dataset",
                 str(tmp_path / "rec"), "--out", str(tmp_path / "y")]) == 2


def test_latest_tap_pools_the_installed_chunk() -> None:
    tap_hook = LatestTap(TapDims(visual=4, language=3))
    assert tap_hook.row()["features.origin"] == -1 and np.isnan(tap_hook.row()["features.visual"]).all()
    from vlaconf.confidence.tap import FeatureTap

    vis = np.arange(8, dtype=np.float32).reshape(2, 4)
    lang = np.arange(9, dtype=np.float32).reshape(3, 3)
    out = PolicyOutput(actions=np.zeros((16, 8)), features=FeatureTap(
        visual=vis, language=lang, language_mask=np.array([True, True, False])))
    obs = Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.0, gripper_command=0.0,
                      instruction="x", step=12, timestamp=0.0)
    tap_hook.on_chunk(out, obs)
    row = tap_hook.row()
    assert row["features.origin"] == 12
    np.testing.assert_allclose(row["features.visual"], vis.mean(0))
    np.testing.assert_allclose(row["features.language"], lang[:2].mean(0))
    tap_hook.on_chunk(PolicyOutput(actions=np.zeros((16, 8))), obs)  # no features: missing
    assert tap_hook.row()["features.origin"] == -1


def tiny_estimator(path: Path, *, online: PlattParams | None) -> Path:
    """A VLAConf head for the tiny VLA's widths (32, 32, 8), briefly trained on random steps."""
    rng = np.random.default_rng(0)
    n = 64
    samples = StepSamples(visual=rng.normal(size=(n, 32)).astype(np.float32),
                          language=rng.normal(size=(n, 32)).astype(np.float32),
                          proprio=rng.normal(size=(n, 8)).astype(np.float32),
                          steps=np.arange(1, n + 1), episode_ids=["e"] * n)
    head = HeadConfig(visual_dim=32, language_dim=32, proprio_dim=8, mix_hidden=16, feature_dim=16,
                      proj_dim=16, head_hidden=16, cond_hidden=16, coin_dim=8)
    ckpt = train(samples, head, TrainConfig(steps=5, batch_size=16), progress=False)
    from dataclasses import replace

    save_estimator(replace(ckpt, calibration=Calibration(online=online)), path)
    return path


def test_estimator_is_checked_against_the_policy(tmp_path: Path, vla: Path) -> None:
    dims = tap_dims(BuiltinVLA(vla))
    assert dims == TapDims(visual=32, language=32)
    good = tiny_estimator(tmp_path / "e.safetensors", online=PlattParams(a=1.0, b=0.0))
    assert load_estimator(good, dims).cfg.visual_dim == 32
    with pytest.raises(ValueError, match="head.visual_dim"):
        load_estimator(good, TapDims(visual=128, language=32))
    with pytest.raises(ValueError, match="no features"):
        load_estimator(good, None)
    raw = tiny_estimator(tmp_path / "raw.safetensors", online=None)
    with pytest.raises(ValueError, match="calibration.online"):
        load_estimator(raw, dims)
    with pytest.raises(ValueError, match="not a VLAConf estimator"):
        load_estimator(vla, dims)
    assert tap_dims(BuiltinVLA(vla)) == dims and tap_dims(object()) is None
    from vlaconf.confidence.estimator import Estimator
    from vlaconf.runtime.sources import EstimatorConfidence, PreparingPolicy

    wrapped = PreparingPolicy(BuiltinVLA(vla), EstimatorConfidence(Estimator.load(good)))
    assert tap_dims(wrapped) == dims


def test_deploy_refuses_an_estimator_without_a_feature_policy(tmp_path: Path) -> None:
    from vlaconf.runtime.cli import main as deploy

    est = str(tmp_path / "e.safetensors")
    assert deploy(["--task", "cup_on_table", "--assist", "--estimator", est]) == 2
    assert deploy(["--task", "cup_on_table", "--estimator", est]) == 2
    assert deploy(["--task", "cup_on_table", "--assist", "--estimator", est,
                   "--trigger-script", "1-2"]) == 2


class Recording(BuiltinVLA):
    """The built-in VLA, keeping each observation and the output it gave."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, flow_steps=2, threads=1)
        self.seen: dict[int, PolicyOutput] = {}

    def infer(self, obs: Observation) -> PolicyOutput:
        out = super().infer(obs)
        self.seen[obs.step] = out
        return out


def _episode(tmp_path: Path, vla: Path, *, estimator: Path | None, time_limit_s: float,
             min_step: int = 1) -> tuple[Any, Recording, Path]:
    """One lockstep cup episode of the tiny VLA, recorded with features (and assisted)."""
    from vlaconf.drivers.description import load_robot
    from vlaconf.policies.vla_checkpoint import load
    from vlaconf.runtime.assist import AssistHook
    from vlaconf.runtime.collect import record_sizes
    from vlaconf.runtime.episode import EpisodeSpec
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.recorder import EpisodeRecorder
    from vlaconf.runtime.sim_stack import build_sim_stack, sim_leader
    from vlaconf.runtime.sources import EstimatorConfidence
    from vlaconf.sim.task_config import load_task
    from vlaconf.supervisor.config import load_supervisor_config
    from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook

    robot, task = load_robot("fr3"), load_task("cup_on_table")
    ck = load(vla)  # random weights: clip to a small box around home so nothing wild is sent
    home = np.asarray(robot.home, np.float32)
    ck.norm.action_low[:7], ck.norm.action_high[:7] = home - 0.05, home + 0.05
    save(ck, vla)
    stack = build_sim_stack(robot, task, LOOP, realtime=False)
    policy = Recording(vla)
    dims = tap_dims(policy)
    assert dims is not None
    taps = LatestTap(dims)
    cfg = load_supervisor_config()
    cfg = cfg.model_copy(update={"trigger": cfg.trigger.model_copy(update={"min_step": min_step})})
    safety = SafetyFilter(robot, cfg.safety, period_s=LOOP.period)
    hooks: list[Any] = [taps]
    assist = None
    if estimator is not None:
        assist = AssistHook(cfg, robot.limits, sim_leader(stack, robot),
                            EstimatorConfidence(load_estimator(estimator, dims)),
                            period_s=LOOP.period, safety=safety)
        hooks.append(assist)
    hooks.append(SafetyFilterHook(safety))
    root = tmp_path / "run"
    rec = EpisodeRecorder.open(root, cameras=record_sizes(task), loop=LOOP, robot=robot.name,
                               supervisor_state=None if assist is None else assist.state_at,
                               taps=taps)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=LOOP, hooks=hooks, sinks=[rec],
                       record_images=True)
    try:
        spec = EpisodeSpec(index=0, seed=0, task=task.name, instruction=INSTRUCTION,
                           start_pose=robot.home, time_limit_s=time_limit_s)
        result = asyncio.run(loop.run_episode(spec))
    finally:
        loop.close()
        stack.close()
        rec.close()
    return result, policy, root


@pytest.mark.slow
def test_recorded_features_are_the_online_taps_and_extraction_matches(tmp_path: Path, vla: Path
                                                                      ) -> None:
    result, policy, root = _episode(tmp_path, vla, estimator=None, time_limit_s=2.0)
    cols = DatasetReader(root).read_steps(0)
    n = result.steps + 1
    origins = cols["features.origin"]
    # The loop's schedule is what chunk_origins replays.
    assert origins.tolist() == chunk_origins(n, loop=LOOP, chunk=16).tolist()
    assert set(origins.tolist()) <= set(policy.seen)
    for k in range(n):  # each row holds the pooled tap of the chunk installed at that step
        tap = policy.seen[int(origins[k])].features
        np.testing.assert_array_equal(cols["features.visual"][k],
                                      pool(tap.visual, tap.visual_mask, 32, "visual"))
        np.testing.assert_array_equal(cols["features.language"][k],
                                      pool(tap.language, tap.language_mask, 32, "language"))
    # Offline extraction from the recording: same origins; features differ only by what the
    # H.264 codec changed in the frames.
    extract(vla, root, tmp_path / "feat", progress=False)
    off = DatasetReader(tmp_path / "feat").read_steps(0)
    assert off["features.origin"].tolist() == origins.tolist()
    gap = np.abs(off["features.visual"] - cols["features.visual"]).max()
    scale = np.abs(cols["features.visual"]).max()
    assert gap < 0.05 * scale, (gap, scale)


@pytest.mark.slow
def test_assisted_episode_on_the_estimator_hands_off_and_records_the_intervention(
        tmp_path: Path, vla: Path) -> None:
    # Calibrated so every step reads p < tau; the trigger acts from step 45 on.
    est = tiny_estimator(tmp_path / "e.safetensors", online=PlattParams(a=1.0, b=-4.0))
    result, _, root = _episode(tmp_path, vla, estimator=est, time_limit_s=8.0, min_step=45)
    notes = result.notes["assist"]
    assert isinstance(notes, dict)
    assert notes["confidence_source"] == "vlaconf" and notes["handoffs"] >= 1
    assert all(p is not None and p < 0.5 for p in notes["p"])
    states = [e[3] for e in notes["events"]]
    assert notes["events"][0][0] == 45
    assert states[:5] == ["alert", "engaging", "teleop", "returning", "autonomous"], notes["events"]
    cols = DatasetReader(root).read_steps(0)
    teleop = cols["supervisor_state"] == "teleop"
    # Bounded: K = 4 chunks of 8 steps per handoff (a later one may be cut by the episode's
    # end), every one recorded as an intervention.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], teleop.astype(np.int8), [0]])))
    runs = (edges[1::2] - edges[::2]).tolist()
    assert runs[0] == 32 and all(r <= 32 for r in runs) and len(runs) <= notes["handoffs"]
    assert notes["teleop_steps"] == int(teleop.sum())
    np.testing.assert_array_equal(cols["intervention"], cols["command_source"] == "teleop")
    assert cols["intervention"][teleop].all() and not cols["intervention"][~teleop].any()
    assert np.isfinite(cols["features.visual"]).all()
