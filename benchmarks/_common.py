"""Shared helpers of the benchmark scripts: devices, timing, JSON lines, tables."""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def host_devices(count: int | None = None) -> None:
    """Split the CPU into one XLA device per core (must run before JAX is imported)."""
    count = count or os.cpu_count() or 1
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}"
    os.environ.setdefault("EQX_ON_ERROR", "nan")


def setup_jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def machine() -> dict:
    """The machine the numbers come from."""
    import jax

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "python": platform.python_version(),
    }


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small sizes, for CI (minutes)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats (the minimum is kept)")
    p.add_argument("--jsonl", type=Path, default=None, help="also append the JSON lines here")
    return p


class Reporter:
    """Prints one JSON line per case (and appends them to `--jsonl`), then a table."""

    def __init__(self, benchmark: str, args):
        self.benchmark, self.args, self.rows = benchmark, args, []
        info = {"benchmark": benchmark, "case": "machine", "quick": args.quick, **machine()}
        self.emit(info)

    def emit(self, record: dict) -> None:
        record = {"benchmark": self.benchmark, **record}
        line = json.dumps(record, default=float)
        print(line, flush=True)
        if self.args.jsonl is not None:
            with self.args.jsonl.open("a") as f:
                f.write(line + "\n")
        if record.get("case") != "machine":
            self.rows.append(record)

    def table(self, columns: list[str], title: str | None = None, cases=None) -> str:
        rows = [r for r in self.rows if cases is None or r.get("case") in cases]
        cells = [[_fmt(r.get(c)) for c in columns] for r in rows]
        widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
        lines = []
        if title:
            lines.append(f"\n{title}")
        lines.append(
            "| " + " | ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)) + " |"
        )
        lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
        for row in cells:
            lines.append(
                "| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |"
            )
        text = "\n".join(lines)
        print(text, file=sys.stderr, flush=True)
        return text


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
            return f"{value:.3g}"
        return f"{value:.4g}"
    return str(value)


def steady(fn, repeats: int) -> tuple[float, list[float]]:
    """Minimum and all wall times of `repeats` calls of `fn()` (already compiled)."""
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        fn()
        times.append(time.perf_counter() - began)
    return min(times), times
