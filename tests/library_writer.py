"""Test helper (not a test): one library writer in its own process.

    python tests/library_writer.py capture ROOT SUBJECT CAPTURED_AT
    python tests/library_writer.py subject ROOT SUBJECT
    python tests/library_writer.py remove ROOT SUBJECT [CAPTURE]
    python tests/library_writer.py edit ROOT SUBJECT DISPLAY_NAME
    python tests/library_writer.py import ROOT OTHER_ROOT

``capture`` adds a capture of a small tube avatar to an existing subject; ``subject``
creates a subject; ``remove`` removes a capture, or the subject without one; ``edit``
renames a subject; ``import`` copies another library's captures. Environment:

    LIBRARY_WRITER_PAUSE_AT   a stage name (avatars.library.CAPTURE_STAGES,
                              SUBJECT_STAGES, REMOVE_STAGES, EDIT_STAGES,
                              IMPORT_STAGES): print ``PAUSED <stage>`` there and sleep
                              until killed (the crash-safety tests SIGKILL it then).
    LIBRARY_WRITER_HOLD       ``<stage>:<seconds>``: sleep that long at that stage, then go
                              on (keeps the lock held so a second writer must wait).
    LIBRARY_WRITER_GO         a path: print ``READY``, wait until that file exists, then
                              write (a start barrier for concurrent writers).

Prints ``STAGE <name> <time.time()>`` as each stage passes and ``DONE <id>`` at the end.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avatars.library import Library  # noqa: E402
from avatars.synthetic import tube_avatar  # noqa: E402


def say(line: str) -> None:
    print(line, flush=True)


def stage_hook(name: str) -> None:
    """Report the stage; pause forever or hold as the environment asks."""
    say(f"STAGE {name} {time.time():.6f}")
    if os.environ.get("LIBRARY_WRITER_PAUSE_AT") == name:
        say(f"PAUSED {name}")
        while True:
            time.sleep(60)
    hold_stage, _, seconds = os.environ.get("LIBRARY_WRITER_HOLD", "").partition(":")
    if hold_stage == name:
        time.sleep(float(seconds))


def wait_for_go() -> None:
    go = os.environ.get("LIBRARY_WRITER_GO")
    if not go:
        return
    say("READY")
    deadline = time.monotonic() + 30.0
    while not os.path.exists(go):
        if time.monotonic() > deadline:
            raise SystemExit(f"library_writer: {go} did not appear within 30 s")
        time.sleep(0.005)


def main(argv: list[str]) -> int:
    mode, root, subject = argv[:3]
    avatar = tube_avatar() if mode == "capture" else None
    lib = Library.open(root, stage_hook=stage_hook)
    wait_for_go()
    if mode == "capture":
        capture = lib.add_capture(subject, avatar, argv[3], meta={"writer_pid": os.getpid()})
        say(f"DONE {capture.id}")
    elif mode == "subject":
        say(f"DONE {lib.add_subject(subject).id}")
    elif mode == "remove" and len(argv) > 3:
        say(f"DONE {lib.remove_capture(subject, argv[3]).id}")
    elif mode == "remove":
        say(f"DONE {lib.remove_subject(subject).id}")
    elif mode == "import":
        done = lib.import_from(Library.open(subject))
        say(f"DONE {len(done)}")
    elif mode == "edit":
        say(f"DONE {lib.update_subject(subject, display_name=argv[3]).id}")
    else:
        raise SystemExit(f"library_writer: unknown mode {mode!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
