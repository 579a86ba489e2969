"""The Khronos glTF validator, run through the project's small Node script
(``tools/gltf-validator``, installed from its lock file by ``make test``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

TOOL_DIR = Path(os.environ.get("RAPID_AVATAR_GLTF_VALIDATOR",
                               Path(__file__).resolve().parents[1] / "tools" / "gltf-validator"))


class ValidatorUnavailable(OSError):
    """Node.js or the installed validator package is missing."""


@dataclass(frozen=True)
class Report:
    """The validator's verdict on one file."""

    file: str
    errors: int
    warnings: int
    infos: int
    messages: list[dict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No errors and no warnings."""
        return self.errors == 0 and self.warnings == 0

    def summary(self, limit: int = 5) -> str:
        lines = [f"{self.file}: {self.errors} errors, {self.warnings} warnings, {self.infos} infos"]
        for m in self.messages[:limit]:
            lines.append(f"  [{m['severity']}] {m['code']} at {m.get('pointer')}: {m['message']}")
        return "\n".join(lines)


def available() -> bool:
    return shutil.which("node") is not None and (TOOL_DIR / "node_modules" / "gltf-validator").is_dir()


def validate(*paths) -> list[Report]:
    """Validate each file; one :class:`Report` per path, in order."""
    node = shutil.which("node")
    if node is None:
        raise ValidatorUnavailable("the glTF validator needs Node.js ('node' is not on PATH)")
    if not (TOOL_DIR / "node_modules" / "gltf-validator").is_dir():
        raise ValidatorUnavailable(f"the glTF validator is not installed: run "
                                   f"'npm ci' in {TOOL_DIR} (make test does)")
    files = [str(Path(p).resolve()) for p in paths]
    proc = subprocess.run([node, str(TOOL_DIR / "validate.mjs"), *files],
                          capture_output=True, text=True, timeout=300)
    if proc.returncode not in (0, 1):
        raise ValidatorUnavailable(f"the glTF validator failed (exit {proc.returncode}): "
                                   f"{proc.stderr.strip()[-500:]}")
    return [Report(r["file"], r["numErrors"], r["numWarnings"], r["numInfos"], r["messages"])
            for r in json.loads(proc.stdout)]
