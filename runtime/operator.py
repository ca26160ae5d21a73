"""Operator labelling for calibration rollouts (`vlaconf-deploy --collect`).

On hardware nobody in software knows whether an episode succeeded, and calibration
needs labelled rollouts. With `--collect`, episodes run unassisted; when one ends (the
arm already at rest) the operator labels it by key, and the label becomes the
episode's `success` in the recording, the judge's verdict (sim, HIL) kept beside it in
`extra.label`. Before every episode after the first the operator confirms that the
scene is reset; only then does the arm move to the start pose.

Keys (a foot pedal that types keys works the same; map its switches to `y` and `n`):
  y = success, n = failure, u = unknown (kept unlabelled), q = stop after this episode;
  at the reset prompt: Enter (or y) = go, q = stop;
  after an arm fault (hardware): r = recover (libfranka's error recovery), q = stop.
Input is read a line at a time from `stream` (stdin by default), so a terminal, a
pedal and a script all drive it the same way; end of input counts as q.
"""

from __future__ import annotations

import sys
from typing import TextIO

from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec

LABELS = {"y": True, "n": False, "u": None}


class OperatorStop(Exception):
    """The operator asked to stop the session (q or end of input)."""


class OperatorLabeller:
    """A `LoopHook` that asks the operator for each episode's label at its end.

    prompt: where questions are written (stderr by default, so stdout stays the results).
    """

    def __init__(self, stream: TextIO | None = None, prompt: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stdin
        self.prompt = prompt if prompt is not None else sys.stderr
        self.stop_requested = False
        self.labels: list[bool | None] = []

    def _ask(self, question: str, allowed: str) -> str:
        """One key of `allowed` (first letter of the line, lower case); re-asks on others."""
        while True:
            self.prompt.write(question)
            self.prompt.flush()
            line = self.stream.readline()
            if not line:
                return "q"  # end of input: nobody is there to label or reset
            key = line.strip().lower()[:1]
            if key == "" and "\n" in allowed:
                return "\n"
            if key and key in allowed:
                return key
            self.prompt.write(f"  '{line.strip()}' is not one of {sorted(set(allowed) - {chr(10)})}\n")

    def confirm_reset(self, spec: EpisodeSpec) -> None:
        """Block until the operator says the scene is reset; `OperatorStop` on q."""
        key = self._ask(f"episode {spec.index} (seed {spec.seed}): reset the scene, then Enter "
                        "to move to the start pose (q = stop): ", "\nyq")
        if key == "q":
            raise OperatorStop("stopped by the operator before the episode")

    def confirm_recover(self, fault: str) -> bool:
        """After an arm fault (a reflex, a libfranka error): True once the operator has looked
        and asks for recovery (r), False to stop (q). Nothing recovers without this."""
        key = self._ask(f"arm fault: {fault}. Clear the cause, then r = recover, q = stop: ", "rq")
        return key == "r"

    # --- LoopHook -------------------------------------------------------------------------

    def on_episode_start(self, spec: EpisodeSpec) -> None:
        return None

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None:
        return None

    def on_step(self, obs: Observation, proposed: Command) -> Command:
        return proposed

    def on_episode_end(self, result: EpisodeResult) -> None:
        judge = result.success
        shown = {True: "success", False: "failure", None: "no judge"}[judge]
        key = self._ask(f"episode {result.spec.index} ended ({result.reason}; judge: {shown}). "
                        "Label: y = success, n = failure, u = unknown, q = stop: ", "ynuq")
        if key == "q":
            self.stop_requested = True
            label = None  # stopping without a label: the episode is kept, unlabelled
        else:
            label = LABELS[key]
        result.success = label
        if label is not True:
            result.first_success_step = None
        result.notes["label"] = {"source": "operator", "operator": label, "judge": judge}
        self.labels.append(label)
