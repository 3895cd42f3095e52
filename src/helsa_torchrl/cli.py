"""The entry points' command-line plumbing (train, evaluate, reproduce): bad input becomes one line on
stderr and exit status 2, and third-party output known to be harmless is filtered, so that a command
prints only its own progress, results and errors."""

from __future__ import annotations

import functools
import logging
import os
import re
import sys
from collections.abc import Callable
from typing import Any

from hydra.errors import HydraException, OverrideParseException
from omegaconf.errors import OmegaConfBaseException

__all__ = ["BAD_INPUT", "exits_on_bad_input", "one_line", "quiet_third_party", "run"]

# what a command raises for bad input: our checks (ValueError) and Hydra's composition (unknown keys,
# wrong types, a missing config group option)
BAD_INPUT = (ValueError, HydraException, OmegaConfBaseException)
# the detail lines of OmegaConf's and Hydra's messages that repeat the key or list the search path
_DETAIL = re.compile(r"^\s*(full_key:|object_type=|reference_type=|provider=|Config search path:)")
_FULL_ERROR = [False]  # HYDRA_FULL_ERROR=1 as the caller set it: raise, traceback and all
_OPTION = re.compile(r"[\w./-]+")  # one option of a config group, as Hydra lists them


def quiet_third_party() -> None:
    """Filter the third-party warnings and logs known to be harmless, each by its message or logger."""
    # TorchRL logs every replay buffer's storage allocation at INFO; RL_LOGGING_LEVEL (TorchRL's own
    # setting, read when torchrl is imported) still overrides this
    level = os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    logging.getLogger("torchrl").setLevel(level)


def one_line(err: BaseException) -> str:
    """`err`'s message on one line: a Hydra error's first line, its OmegaConf cause, then its other
    lines (a config group's options listed after their heading), the repeated key and search-path
    lines left out."""
    lines = str(err).splitlines()
    if isinstance(err, OverrideParseException):  # its message does not say which override
        lines[:1] = [f"cannot parse {err.override!r}: {lines[0] if lines else ''}"]
    if isinstance(err, HydraException) and isinstance(err.__cause__, OmegaConfBaseException):
        lines[1:1] = str(err.__cause__).splitlines()
    lines = [line.strip() for line in lines if line.strip() and not _DETAIL.match(line)]
    if not lines:
        return type(err).__name__
    first, *others = lines
    parts: list[str] = [first.rstrip(".")]
    listing = False
    for line in others:
        if listing and _OPTION.fullmatch(line):
            parts[-1] += ("" if parts[-1].endswith(":") else ",") + " " + line
            continue
        listing = line.endswith(":")
        parts.append(line.rstrip("."))
    head, rest = parts[0], parts[1:]
    return head + (" " if head.endswith(":") else "; ") + "; ".join(rest) if rest else head


def exits_on_bad_input(prog: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a Hydra task function: bad input raised while it runs prints ``prog: message`` on one
    line and exits with status 2 (before Hydra adds its own lines)."""

    def decorate(task: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(task)
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            try:
                return task(*args, **kwargs)
            except BAD_INPUT as err:
                if _FULL_ERROR[0]:
                    raise
                print(f"{prog}: {one_line(err)}", file=sys.stderr)
                sys.exit(2)

        return wrapped

    return decorate


def run(entry: Callable[[], None], prog: str) -> None:
    """Run a Hydra entry point; bad input (`BAD_INPUT`) prints ``prog: message`` on one line and exits
    with status 2. With HYDRA_FULL_ERROR=1 set by the caller the error is raised, traceback and all."""
    quiet_third_party()
    _FULL_ERROR[0] = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra then raises what it would print with its trailer
    try:
        entry()
    except BAD_INPUT as err:  # composing the config: unknown keys, wrong types, missing options
        if _FULL_ERROR[0]:
            raise
        print(f"{prog}: {one_line(err)}", file=sys.stderr)
        sys.exit(2)
