"""What every course command line shares: quiet start-up and one way of reporting errors.

A learner who types a wrong path or number should read one line that names the problem and the
fix, not forty lines of traceback whose last line says the same; ``--traceback`` (or
``COURSE_DEBUG=1``) brings the traceback back for whoever debugs the course itself. Exit status 2
means "the command was used wrongly", as for argparse's own usage errors.

This module imports only the standard library: ``--help`` of every CLI must stay instant.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import warnings
from collections.abc import Callable, Sequence

USAGE_ERROR = 2
TRACEBACK_FLAG = "--traceback"
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, NotADirectoryError, PermissionError)
"""Errors whose message is the whole story: bad arguments, missing files (the course's own errors,
e.g. ``course_lib.datasets.DamagedDatasetError``, derive from ``ValueError``)."""

UNACTIONABLE_WARNINGS = (
    # PEFT 0.22 asks for transformers >= 5.6; the course pins 5.5 (LeRobot 0.6.1's range) on purpose.
    (FutureWarning, r"Support for Transformers < 5\.6 is deprecated in PEFT"),
)
UNACTIONABLE_LOG_RECORDS = {
    # bitsandbytes looks for optional CPU kernels when LeRobot's policy registry imports diffusers;
    # the course never runs 4-bit CPU kernels, so "pip install kernels" would change nothing.
    "bitsandbytes.backends.cpu.ops": "Failed to load CPU gemm_4bit_forward",
}


class _DropMessage(logging.Filter):
    def __init__(self, prefix: str):
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.prefix)


def quiet_unactionable_warnings() -> None:
    """Silence the start-up warnings of LeRobot's dependencies that no learner can act on.

    They come from LeRobot itself (``import lerobot.policies`` pulls in PEFT and, through GR00T's
    diffusers import, bitsandbytes), so they appear in LeRobot's own CLIs too. Only these exact
    messages are dropped; every other warning still shows. Calling this twice is harmless.
    """
    for category, message in UNACTIONABLE_WARNINGS:
        warnings.filterwarnings("ignore", message=message, category=category)
    for logger_name, prefix in UNACTIONABLE_LOG_RECORDS.items():
        logger = logging.getLogger(logger_name)
        if not any(isinstance(f, _DropMessage) and f.prefix == prefix for f in logger.filters):
            logger.addFilter(_DropMessage(prefix))


def parser(description: str, **kwargs) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` that documents ``--traceback`` (:func:`run` handles the flag itself)."""
    result = argparse.ArgumentParser(description=description, **kwargs)
    result.add_argument(TRACEBACK_FLAG, action="store_true",
                        help="on an error, show the full Python traceback (also: COURSE_DEBUG=1)")
    return result


def run(main: Callable[[list[str]], int], argv: Sequence[str] | None = None) -> int:
    """Run a CLI's ``main(argv)``: a known user error becomes ``error: <message>`` and exit status 2.

    ``--traceback`` is taken out of ``argv`` here, before ``main`` parses it, so that errors raised
    while parsing or loading settings (e.g. ``COURSE_SCALE=huge``) are covered as well.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = TRACEBACK_FLAG in argv or os.environ.get("COURSE_DEBUG", "") not in ("", "0")
    argv = [arg for arg in argv if arg != TRACEBACK_FLAG]
    quiet_unactionable_warnings()
    try:
        return main(argv)
    except USER_ERRORS as error:
        if debug:
            raise
        print(f"error: {error}", file=sys.stderr)
        print(f"(for the full traceback, run again with {TRACEBACK_FLAG} or COURSE_DEBUG=1)", file=sys.stderr)
        return USAGE_ERROR


def at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= minimum``, refused while parsing, before anything loads."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse
