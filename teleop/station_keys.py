"""The operator station's key map (one place, so the view's help, the docs and the tests agree).

Keys are single characters, as a terminal in cbreak mode delivers them. A foot pedal is
a USB keyboard to the host: program it to send one of these keys (docs/teleop.md,
"Pedals"). Line mode (`vlaconf-teleop --no-tty`) reads one key per stdin line, with
`space` and `tab` spelled out; any other line is refused whole (a stray word must not
become a string of key presses).
"""

from __future__ import annotations

# key -> (action, what it does)
KEYS: dict[str, tuple[str, str]] = {
    "c": ("claim", "claim the focused robot's open alert"),
    "C": ("take", "take control of the focused robot with no alert open"),
    " ": ("pedal", "pedal: claim the open alert when free, release when holding"),
    "r": ("release", "hand the held robot back to the policy"),
    "e": ("estop", "software e-stop of the focused robot (latches until resume)"),
    "u": ("resume", "clear the focused robot's e-stop latch"),
    "n": ("next", "focus the next robot"),
    "\t": ("next", "focus the next robot"),
    **{str(j): ("joint", f"sim device: select joint {j}") for j in range(1, 8)},
    "+": ("jog+", "sim device: nudge the selected joint up"),
    "=": ("jog+", "sim device: nudge the selected joint up"),
    "-": ("jog-", "sim device: nudge the selected joint down"),
    "0": ("zero", "sim device: nudges back to zero"),
    "g": ("gripper", "sim device: toggle the gripper"),
    "s": ("status", "print the whole view once (line mode)"),
    "q": ("quit", "quit, releasing any claim"),
}
KEY_NAMES = {"space": " ", "tab": "\t"}
JOG_ACTIONS = ("joint", "jog+", "jog-", "zero", "gripper")


def action_of(key: str) -> str | None:
    """The action a key press asks for (None: not a station key)."""
    entry = KEYS.get(key)
    return None if entry is None else entry[0]


def key_of_line(line: str) -> str | None:
    """A line-mode input line -> its key (None for a blank line); `ValueError` naming the
    line when it is neither one key nor a key name."""
    text = line.strip()
    if not text:
        return None
    if text.lower() in KEY_NAMES:
        return KEY_NAMES[text.lower()]
    if len(text) == 1 and text in KEYS:
        return text
    raise ValueError(f"line {text[:40]!r} is not a station key (one of {key_list()}, space, tab)")


def key_list() -> str:
    """The printable keys, sorted, space separated (for messages)."""
    return " ".join(sorted(k for k in KEYS if k.strip()))
