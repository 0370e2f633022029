"""Progress of a run: a live bar on a terminal, periodic plain lines otherwise, with a per-stage ETA."""
from __future__ import annotations

import sys
import threading
import time


class Progress:
    """A live bar on a terminal, periodic plain lines otherwise, nothing with quiet=True."""

    def __init__(self, total: int, quiet: bool = False, stream=None, interval: float = 10.0,
                 stages: list[str] | None = None, slots: int = 1):
        """stages: the stage name of every task to run (for a per-stage ETA); slots: parallel workers."""
        self.total, self.done, self.running, self.failed = total, 0, 0, 0
        self.remaining: dict[str, int] = {}
        for name in stages or []:
            self.remaining[name] = self.remaining.get(name, 0) + 1
        self.seconds: dict[str, list[float]] = {}
        self.slots = max(1, slots)
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval = interval
        self.start = time.time()
        self._last = 0.0
        self._bar = None
        if not quiet and self.tty and total:
            from tqdm import tqdm

            import shutil

            width = shutil.get_terminal_size((0, 0)).columns
            self._bar = tqdm(total=total, file=self.stream, unit="task", desc="v360",
                             dynamic_ncols=width > 0, ncols=None if width > 0 else 100)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._beat = None
        if not quiet and total:
            # long tasks (renders) must not leave the log silent: a heartbeat repeats the state
            self._beat = threading.Thread(target=self._heartbeat, daemon=True)
            self._beat.start()

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.interval if self._bar is None else 1.0):
            with self._lock:
                if self._bar is not None:
                    self._bar.refresh()
                elif time.time() - self._last >= self.interval:
                    self._line("")

    def eta(self) -> str:
        """Remaining time: per stage, tasks left x that stage's mean task time (stages with no finished
        task yet use the slowest known stage), over the parallel slots. Renders dominate and vary."""
        finished = self.done + self.failed
        if not finished:
            return "?"
        if not self.seconds:
            rate = (time.time() - self.start) / finished
            s = int(rate * (self.total - finished))
        else:
            means = {k: sum(v) / len(v) for k, v in self.seconds.items()}
            slowest = max(means.values())
            s = int(sum(n * means.get(k, slowest) for k, n in self.remaining.items()) / self.slots)
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"

    def finished_task(self, stage: str, seconds: float | None) -> None:
        """Record one finished (or failed) task of `stage` for the ETA."""
        with self._lock:
            if stage in self.remaining:
                self.remaining[stage] = max(0, self.remaining[stage] - 1)
            if seconds is not None:
                self.seconds.setdefault(stage, []).append(float(seconds))

    def update(self, *, done: int = 0, failed: int = 0, running: int | None = None, last: str = "") -> None:
        self.done += done
        self.failed += failed
        if running is not None:
            self.running = running
        if self.quiet:
            return
        if self._bar is not None:
            with self._lock:
                self._bar.update(done + failed)
                self._bar.set_postfix_str(f"running {self.running}, failed {self.failed}", refresh=True)
            return
        with self._lock:
            if time.time() - self._last >= self.interval or self.done + self.failed == self.total:
                self._line(last)

    def _line(self, last: str) -> None:
        self._last = time.time()
        print(f"[v360] {self.done}/{self.total} tasks done, {self.running} running, {self.failed} failed, "
              f"elapsed {int(self._last - self.start)} s, ETA {self.eta()}" + (f" (last: {last})" if last else ""),
              file=self.stream, flush=True)

    def close(self) -> None:
        self._stop.set()
        if self._bar is not None:
            self._bar.close()
