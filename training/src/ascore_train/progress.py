"""Progress over a loop's items: tqdm's bar on a terminal, else one plain line at every tenth of them, as `ascore
eval` prints (a log keeps no carriage returns; issue 20)."""

from __future__ import annotations

import json
import sys
import time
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


class ProgressLog:
    """`map --progress-jsonl`: one JSON object per line, appended and flushed at each step, so that a process
    following the file (the server's capture jobs, issue 17) reads whole lines only. Fields: `stage` ("encode" or
    "train"), `done` and `total` (frames, or seconds or steps of training), `t_s` (seconds
    since the start) and, while training, `iteration`, `loss_m` and `eta_s`. No path: every call does nothing."""

    def __init__(self, path: str | None):
        self._clock = time.perf_counter
        self._started = self._clock()
        self._file = open(path, "a", encoding="utf-8") if path else None  # noqa: SIM115 (open for the run's life)

    def write(self, stage: str, done: float, total: float, **extra) -> None:
        if self._file is None:
            return
        record = {"stage": stage, "done": done, "total": total, "t_s": round(self._clock() - self._started, 2)}
        self._file.write(json.dumps(record | extra) + "\n")
        self._file.flush()

    def frames(self, items: Iterable[T], stage: str) -> Iterator[T]:
        """`items`, with a line after each one."""
        items = list(items)
        for done, item in enumerate(items, start=1):
            yield item
            self.write(stage, done, len(items))
