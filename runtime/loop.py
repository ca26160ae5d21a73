"""The asyncio control loop: observe, schedule chunks, decide, command, record, tick.

One cycle per control period (15 Hz by default):
1. observe: arm state, gripper state, camera frames (a stale frame holds the arm);
2. judge: the environment's success predicate (sim) ends the episode at success;
3. schedule: install an arrived chunk aligned to now; request the next one early,
   off the loop (a worker thread), from the measured inference latency;
4. decide: the due row becomes a `Command`; hooks (estimator, supervisor) may replace it;
5. command: the driver refuses invalid targets (the arm holds instead);
6. record: every cycle goes to the sinks;
7. tick: the injected clock advances (lockstep) or sleeps to the next deadline.

Every episode runs inside `try/finally`: whatever happens, the arm is told to hold
and comes to rest before `run_episode` returns or raises.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vlaconf.drivers.base import Arm, Camera, Gripper, InvalidCommandError, StaleFrameError
from vlaconf.policies.base import Observation, Policy, PolicyOutput, RemotePolicyError
from vlaconf.runtime.chunks import ChunkSchedule
from vlaconf.runtime.clock import Clock
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import (
    Command,
    Environment,
    EpisodeAbort,
    EpisodeResult,
    EpisodeSpec,
    LoopHook,
    StepRecord,
    StepSink,
)
from vlaconf.runtime.timing import CycleStats

log = logging.getLogger(__name__)
HOLD = Command(q=None, gripper=None, source="hold")


@dataclass
class _Pending:
    future: concurrent.futures.Future[tuple[PolicyOutput, float]]
    obs: Observation


def _timed_infer(policy: Policy, obs: Observation) -> tuple[PolicyOutput, float]:
    t0 = time.perf_counter()
    out = policy.infer(obs)
    return out, time.perf_counter() - t0


class ControlLoop:
    def __init__(self, *, arm: Arm, gripper: Gripper, cameras: Sequence[Camera], policy: Policy,
                 clock: Clock, env: Environment, config: LoopConfig,
                 hooks: Sequence[LoopHook] = (), sinks: Sequence[StepSink] = (),
                 record_images: bool = False):
        self.arm, self.gripper, self.cameras = arm, gripper, list(cameras)
        self.policy, self.clock, self.env, self.config = policy, clock, env, config
        self.hooks, self.sinks = list(hooks), list(sinks)
        self._read_cameras = record_images or policy.metadata.uses_images
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._pending: _Pending | None = None
        self._sent_q: np.ndarray | None = None  # last joint target sent (Observation.commanded_q)

    def close(self) -> None:
        self._executor.shutdown(wait=True)

    # --- one episode --------------------------------------------------------------

    async def run_episode(self, spec: EpisodeSpec) -> EpisodeResult:
        wall0 = time.perf_counter()
        await self.env.reset(spec.seed)
        self.policy.reset(instruction=spec.instruction, seed=spec.seed)
        result = EpisodeResult(spec=spec, success=None, first_success_step=None, steps=0,
                               sim_duration_s=0.0, wall_duration_s=0.0, reason="aborted")
        for sink in self.sinks:
            sink.start_episode(spec)
        for hook in self.hooks:
            hook.on_episode_start(spec)
        trips0 = self.arm.watchdog_trips
        self._sent_q = None
        try:
            self.clock.start()
            await self._start_guard(spec.start_pose)
            await self._await_sensors()
            await self._control(spec, result)
        except EpisodeAbort as exc:
            result.reason = f"aborted: {exc}"
            log.warning("episode %d aborted: %s", spec.index, exc)
        finally:
            await self._come_to_rest()
            await self._drain_inference()
            result.wall_duration_s = time.perf_counter() - wall0
            result.watchdog_trips = self.arm.watchdog_trips - trips0
            for hook in self.hooks:
                hook.on_episode_end(result)
            for sink in self.sinks:
                sink.end_episode(result)
        return result

    async def _drain_inference(self) -> None:
        """Let an inference still in flight finish, so `policy.reset` never races it."""
        pending, self._pending = self._pending, None
        if pending is not None and not pending.future.done():
            try:
                await asyncio.wait_for(asyncio.wrap_future(pending.future), timeout=30.0)
            except Exception as exc:  # the episode is over; its late chunk is dropped either way
                log.warning("inference in flight at episode end failed: %s", exc)

    async def _come_to_rest(self) -> None:
        await self.arm.hold()
        for _ in range(max(1, round(self.config.settle_s / self.clock.period))):
            await self.clock.tick()

    async def _start_guard(self, target: np.ndarray) -> None:
        """Ruckig move (inside the driver) to the start pose, at rest, before the policy runs."""
        cfg = self.config
        await self.gripper.command(0.0)
        for _ in range(round(cfg.start_timeout_s / self.clock.period)):
            state = await self.arm.state()
            err = float(np.max(np.abs(state.q - target)))
            if err < cfg.start_tolerance_rad and float(np.max(np.abs(state.dq))) < 0.05:
                await self.arm.hold()  # at rest until the first chunk arrives
                return
            await self.arm.command(target)
            await self.clock.tick()
        raise EpisodeAbort(f"start pose not reached within {cfg.start_timeout_s} s (error {err:.3f} rad)")

    async def _await_sensors(self) -> None:
        """Hold until every camera the loop reads has a fresh frame (a reset clears them)."""
        if not self._read_cameras:
            return
        for _ in range(max(1, round(self.config.abort_after_s / self.clock.period))):
            try:
                for cam in self.cameras:
                    await cam.latest(self.config.max_frame_age_s)
                return
            except StaleFrameError:
                await self.clock.tick()
        raise EpisodeAbort("no fresh camera frame before the episode could start")

    async def _control(self, spec: EpisodeSpec, result: EpisodeResult) -> None:
        cfg = self.config
        sched = ChunkSchedule(period=self.clock.period, execute=cfg.execute_steps)
        stats = result.stats
        max_steps = round(spec.time_limit_s / self.clock.period)
        abort_steps = max(1, round(cfg.abort_after_s / self.clock.period))
        t_start = self.clock.now()
        bad_streak = 0
        for step in range(max_steps + 1):
            t0 = time.perf_counter()
            try:
                obs = await self._observe(spec, step, t_start)
            except StaleFrameError as exc:
                stats.stale_frames += 1
                bad_streak += 1
                await self._hold(stats)
                if bad_streak >= abort_steps:
                    raise EpisodeAbort(str(exc)) from exc
                await self.clock.tick()
                continue
            observed = time.perf_counter()
            stats.observe_ms.append((observed - t0) * 1e3)
            success = self.env.success()
            if success:
                result.success, result.first_success_step, result.reason = True, step, "success"
            if step == max_steps and not success:
                result.success = False if success is not None else None
                result.reason = "time_limit"
            result.steps = step
            result.sim_duration_s = obs.timestamp - t_start
            if result.reason in ("success", "time_limit"):
                # The judged observation is recorded too; the arm holds from here.
                await self._hold(stats)
                self._emit(StepRecord(step=step, t=obs.timestamp - t_start, obs=obs,
                                      action=np.full(8, np.nan), command=HOLD, starved=False,
                                      cycle_ms=(time.perf_counter() - t0) * 1e3,
                                      success=bool(success)))
                return
            self._pending, waited = await self._schedule(sched, self._pending, obs, step, stats)
            row = sched.row(step)
            starved = row is None
            if row is None:
                stats.starved += 1
                bad_streak += 1
                if bad_streak >= abort_steps:
                    raise EpisodeAbort(f"no action for {cfg.abort_after_s} s (policy too slow?)")
                proposed = HOLD
            else:
                bad_streak = 0
                proposed = Command(q=row[:7], gripper=float(row[7]), source="policy")
            for hook in self.hooks:
                proposed = hook.on_step(obs, proposed)
            sent = await self._send(proposed, stats)
            cycle_ms = (time.perf_counter() - t0 - waited) * 1e3
            stats.overhead_ms.append(cycle_ms - stats.observe_ms[-1])
            record = StepRecord(step=step, t=obs.timestamp - t_start, obs=obs,
                                action=np.full(8, np.nan) if row is None else row.copy(),
                                command=sent, starved=starved, cycle_ms=cycle_ms,
                                success=bool(success))
            self._emit(record)
            await self.clock.tick()
        # Only reached when the last cycles had no usable observation.
        success = self.env.success()
        result.success = None if success is None else bool(success)
        result.reason = "success" if success else "time_limit"

    # --- pieces of a cycle --------------------------------------------------------

    async def _observe(self, spec: EpisodeSpec, step: int, t_start: float) -> Observation:
        arm, grip = await self.arm.state(), await self.gripper.state()
        images, depth = {}, {}
        if self._read_cameras:
            for cam in self.cameras:
                frame = await cam.latest(self.config.max_frame_age_s)
                images[cam.name] = frame.rgb
                if frame.depth is not None:
                    depth[cam.name] = frame.depth
        return Observation(q=arm.q, dq=arm.dq, gripper_width=grip.width,
                           gripper_command=grip.command, instruction=spec.instruction, step=step,
                           timestamp=arm.timestamp, images=images, depth=depth,
                           sim_state=self.env.privileged(), commanded_q=self._sent_q)

    async def _schedule(self, sched: ChunkSchedule, pending: _Pending | None, obs: Observation,
                        step: int, stats: CycleStats) -> tuple[_Pending | None, float]:
        """Install an arrived chunk, request the next; returns (pending, seconds spent waiting)."""
        waited = 0.0
        first = sched.chunk is None  # nothing to execute yet: the arm holds, wait for it
        if pending is not None:
            due_step = pending.obs.step + self.config.lockstep_inference_steps
            must_wait = first or (not self.clock.realtime and step >= due_step)
            if must_wait and not pending.future.done():
                w0 = time.perf_counter()
                await asyncio.wait([asyncio.wrap_future(pending.future)])  # a failure: _install
                waited = time.perf_counter() - w0
            if pending.future.done() and (self.clock.realtime or step >= due_step or first):
                self._install(sched, pending, step, stats)
                pending = None
        if sched.should_request(step, pending is not None):
            fut = self._executor.submit(_timed_infer, self.policy, obs)
            pending = _Pending(future=fut, obs=obs)
            if sched.chunk is None:
                # Prime: the arm is at rest at the start pose; wait for the first chunk.
                return await self._schedule(sched, pending, obs, step, stats)
        return pending, waited

    def _install(self, sched: ChunkSchedule, pending: _Pending, step: int,
                 stats: CycleStats) -> None:
        """Take the finished inference's chunk (aligned to `step`) and hand its features to hooks."""
        try:
            output, latency = pending.future.result()
        except RemotePolicyError as exc:
            # A remote policy's disconnect, timeout or malformed reply: nothing of it is
            # executed. Mid-episode the queued rows run out and the arm holds (starved, and
            # the starvation abort applies) while the next cycles ask again; hooks hear of it
            # (an alert). Without a first chunk there is nothing to hold on to: abort.
            stats.policy_errors += 1
            log.warning("remote policy error at step %d: %s: %s", step, type(exc).__name__, exc)
            for hook in self.hooks:
                notify = getattr(hook, "on_policy_error", None)
                if notify is not None:
                    notify(exc, step)
            if sched.chunk is None:
                raise EpisodeAbort(f"policy failed: {type(exc).__name__}: {exc}") from exc
            return
        except Exception as exc:  # a policy failure ends the episode; the arm holds
            raise EpisodeAbort(f"policy failed: {type(exc).__name__}: {exc}") from exc
        stats.inference_ms.append(latency * 1e3)
        # Lockstep delivers after a fixed number of steps; scheduling on the measured wall-clock
        # latency there would make the request step, and so the episode, nondeterministic.
        steps = self.config.lockstep_inference_steps
        sched.record_latency(latency if self.clock.realtime else steps * self.clock.period)
        if sched.install(output.actions, pending.obs.step, step):
            for hook in self.hooks:
                hook.on_chunk(output, pending.obs)

    def _emit(self, record: StepRecord) -> None:
        for sink in self.sinks:
            sink.step(record)

    async def _hold(self, stats: CycleStats) -> None:
        stats.holds += 1
        self._sent_q = None
        await self.arm.hold()

    async def _send(self, cmd: Command, stats: CycleStats) -> Command:
        if cmd.q is None:
            await self._hold(stats)
            return cmd
        try:
            await self.arm.command(cmd.q)
            self._sent_q = np.array(cmd.q, dtype=np.float64)
            if cmd.gripper is not None:
                await self.gripper.command(cmd.gripper)
        except InvalidCommandError as exc:
            stats.rejected += 1
            if stats.rejected == 1:
                log.warning("command refused, holding: %s", exc)
            await self._hold(stats)
            return HOLD
        return cmd
