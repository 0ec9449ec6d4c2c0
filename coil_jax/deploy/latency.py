"""Per-stage latency accounting for the control loop: timers, a summary table, JSON and TensorBoard logs."""
from __future__ import annotations

import contextlib
import json
import os
import time

import numpy as np

STAGES = ("capture", "tracking", "pointcloud", "inference", "command")


class LatencyTracker:
    """Collects wall-clock durations per named stage.

    with lat.stage("inference"): ...      # or lat.record("inference", seconds)
    lat.summary() -> {stage: {count, mean_ms, p50_ms, p95_ms, max_ms}}; lat.table() -> str.
    Stages print in `STAGES` order first, then any others in first-use order.
    """

    def __init__(self, clock=time.perf_counter):
        self.clock = clock
        self.samples: dict[str, list[float]] = {}

    @contextlib.contextmanager
    def stage(self, name: str):
        t0 = self.clock()
        try:
            yield
        finally:
            self.record(name, self.clock() - t0)

    def record(self, name: str, seconds: float) -> None:
        if not np.isfinite(seconds) or seconds < 0:
            raise ValueError(f"seconds: expected a finite duration >= 0 for stage {name!r}, got {seconds}")
        self.samples.setdefault(name, []).append(float(seconds))

    def _order(self) -> list[str]:
        return [s for s in STAGES if s in self.samples] + [s for s in self.samples if s not in STAGES]

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for name in self._order():
            ms = np.asarray(self.samples[name]) * 1e3
            out[name] = {"count": int(ms.size), "mean_ms": float(ms.mean()), "p50_ms": float(np.percentile(ms, 50)),
                         "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max()),
                         "total_ms": float(ms.sum())}
        return out

    def table(self) -> str:
        head = f"{'stage':<12} {'count':>6} {'mean ms':>9} {'p50 ms':>9} {'p95 ms':>9} {'max ms':>9}"
        lines = [head, "-" * len(head)]
        for name, s in self.summary().items():
            lines.append(f"{name:<12} {s['count']:>6d} {s['mean_ms']:>9.2f} {s['p50_ms']:>9.2f} "
                         f"{s['p95_ms']:>9.2f} {s['max_ms']:>9.2f}")
        return "\n".join(lines)

    def to_json(self, path: str) -> str:
        """Summary plus raw samples (ms) as JSON."""
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump({"summary": self.summary(),
                       "samples_ms": {k: (np.asarray(v) * 1e3).tolist() for k, v in self.samples.items()}}, f,
                      indent=1)
        return path

    def to_tensorboard(self, logdir_or_writer, step: int = 0) -> None:
        """Scalars `latency/<stage>/<stat>_ms` and a histogram per stage (tensorboardX)."""
        if isinstance(logdir_or_writer, (str, os.PathLike)):
            from tensorboardX import SummaryWriter
            writer, own = SummaryWriter(os.fspath(logdir_or_writer)), True
        else:
            writer, own = logdir_or_writer, False
        for name, s in self.summary().items():
            for stat in ("mean_ms", "p50_ms", "p95_ms", "max_ms"):
                writer.add_scalar(f"latency/{name}/{stat}", s[stat], step)
            writer.add_histogram(f"latency/{name}/ms", np.asarray(self.samples[name]) * 1e3, step)
        if own:
            writer.close()
