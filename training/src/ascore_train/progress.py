"""Progress over a loop's items: tqdm's bar on a terminal, else one plain line at every tenth of them, as `ascore
eval` prints (a log keeps no carriage returns; issue 20)."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(items: Iterable[T], desc: str, unit: str = "frame", enabled: bool = True) -> Iterator[T]:
    items = list(items)
    if not enabled:
        return iter(items)
    if sys.stderr.isatty():
        return iter(tqdm(items, desc=desc, unit=unit))
    return _lines(items, desc, unit)


def _lines(items: list[T], desc: str, unit: str) -> Iterator[T]:
    step = max(1, len(items) // 10)
    for done, item in enumerate(items, start=1):
        yield item
        if done % step == 0 or done == len(items):
            print(f"{desc}: {done}/{len(items)} {unit}s", file=sys.stderr, flush=True)
