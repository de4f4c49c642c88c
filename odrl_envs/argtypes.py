"""argparse ``type=`` checks shared by the command lines of both packages."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def cli_int(lo: int, hi: int) -> Callable[[str], int]:
    """An integer option in [lo, hi]; argparse names the option in its one-line error."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {v}")
        return v
    return parse
