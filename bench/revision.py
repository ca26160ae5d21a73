"""Load a module set as it was at a git revision, for benches that time old code against
new in the same run (`--baseline REV`)."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_revision(rev: str, modules: list[tuple[str, str]]) -> dict[str, types.ModuleType]:
    """Modules (name, path in the repository) as they were at git revision `rev`, loaded in
    order, each seeing the earlier ones under their real names; sys.modules is restored."""
    saved = {name: sys.modules.get(name) for name, _ in modules}
    out: dict[str, types.ModuleType] = {}
    try:
        for name, path in modules:
            src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout
            mod = types.ModuleType(name)
            mod.__package__ = name.rpartition(".")[0]
            mod.__file__ = f"{rev}:{path}"
            sys.modules[name] = mod
            exec(compile(src, mod.__file__, "exec"), mod.__dict__)
            out[name] = mod
    finally:
        for name, old in saved.items():
            if old is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = old
    return out
