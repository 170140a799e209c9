"""Shared pieces of the experiments: the machine, timing, seeds, tables, plots, atomic outputs.

Every experiment module ``experiments/NAME.py`` exposes one entry point::

    def run(out: pathlib.Path, *, quick: bool = False) -> Result

that writes ``out/NAME.md`` (the table, its set-up, the machine, the command
that reproduces it) and ``out/NAME.png`` (a plot), deterministically (every
random choice is seeded from :data:`SEED`), and returns a :class:`Result`.
A module that cannot run here (an optional dependency such as ``mitsuba`` or
``colour-hdri`` is absent) raises :class:`Skip` with the reason; the runner
(``python -m experiments``) prints it and goes on.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import importlib.util
import os
import platform
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from irradiance import atomic_output

__all__ = [
    "SEED",
    "Skip",
    "Result",
    "machine_info",
    "machine_markdown",
    "have",
    "time_call",
    "call_with_timeout",
    "markdown_table",
    "write_report",
    "save_figure",
    "new_figure",
    "command_line",
    "fmt",
]

#: The seed every experiment derives its random choices from.
SEED = 0


class Skip(Exception):
    """This experiment cannot run here (a missing optional dependency, no GL context); the reason says which."""


@dataclasses.dataclass
class Result:
    """What an experiment wrote and a one-line summary of its finding."""

    name: str
    markdown: Path
    plot: Path | None
    summary: str
    rows: list = dataclasses.field(default_factory=list)


def have(module: str) -> bool:
    """Whether ``module`` is importable (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


# --------------------------------------------------------------------------- machine
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _gl_renderer() -> str:
    try:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl")
        try:
            info = ctx.info
            return f"{info.get('GL_RENDERER', '?')} (OpenGL {info.get('GL_VERSION', '?')})"
        finally:
            ctx.release()
    except Exception as exc:  # noqa: BLE001 - any failure means "no GL here", reported as such
        return f"unavailable ({type(exc).__name__}: {exc})"


@functools.lru_cache(maxsize=2)
def machine_info(gl: bool = False) -> dict[str, str]:
    """CPU model, cores, OS, Python/NumPy/JAX versions (and the GL renderer when ``gl``)."""
    import jax

    info = {
        "cpu": _cpu_model(),
        "cores": str(os.cpu_count()),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "jax": f"{jax.__version__} ({jax.default_backend()}, x64 {'on' if jax.config.jax_enable_x64 else 'off'})",
    }
    if gl:
        info["gl"] = _gl_renderer()
    return info


def machine_markdown(gl: bool = False) -> str:
    info = machine_info(gl)
    return "\n".join(f"- {k}: {v}" for k, v in info.items())


def command_line(name: str, quick: bool) -> str:
    return f"python -m experiments {name}" + (" --quick" if quick else "")


# --------------------------------------------------------------------------- timing
def time_call(fn: Callable[[], Any], *, repeats: int = 3, warmup: int = 1) -> tuple[float, Any]:
    """Median wall time (s) of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls, and the last result.

    The warm-up absorbs JIT compilation and caches; the median resists the
    noise of a shared machine.
    """
    result = None
    for _ in range(max(0, warmup)):
        result = fn()
    times = []
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


class _Outcome:
    __slots__ = ("value", "error", "done")

    def __init__(self):
        self.value, self.error, self.done = None, None, False


def call_with_timeout(fn: Callable[[], Any], timeout: float) -> tuple[str, Any]:
    """Run ``fn`` in a daemon thread with a watchdog.

    Returns ``("ok", value)``, ``("raised", exception)`` or ``("hang", None)``
    when ``fn`` has not returned after ``timeout`` seconds (the thread is left
    to finish in the background; the caller moves on). A thread rather than a
    subprocess: a fresh interpreter would pay JAX's import and every JIT
    compilation again for each case.
    """
    outcome = _Outcome()

    def target():
        try:
            outcome.value = fn()
        except BaseException as exc:  # noqa: BLE001 - reported to the caller, whatever it is
            outcome.error = exc
        finally:
            outcome.done = True

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    if not outcome.done:
        return "hang", None
    if outcome.error is not None:
        return "raised", outcome.error
    return "ok", outcome.value


# --------------------------------------------------------------------------- tables and reports
def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: floats to ``digits`` significant digits, None as a dash."""
    if value is None:
        return "–"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if v != v:
            return "NaN"
        if v == 0:
            return "0"
        if abs(v) >= 1e5 or abs(v) < 1e-3:
            return f"{v:.{max(digits - 1, 0)}e}"
        return f"{v:.{digits}g}"
    return str(value).replace("|", "\\|").replace("\n", " ")


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(fmt(c) for c in row) + " |")
    return "\n".join(lines)


def write_report(out: Path, name: str, *, title: str, setup: str, sections: Sequence[tuple[str, str]],
                 findings: str, quick: bool, gl: bool = False, elapsed_s: float | None = None) -> Path:
    """Write ``out/NAME.md`` atomically: title, findings, set-up, sections (heading, body), machine, command."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [f"# {title}", "", f"**Finding.** {findings}", "", "## Set-up", "", setup.strip(), ""]
    for heading, body in sections:
        parts += [f"## {heading}", "", body.strip(), ""]
    parts += ["## Machine", "", machine_markdown(gl), ""]
    run_line = f"Run {stamp}" + (f", {elapsed_s:.0f} s" if elapsed_s is not None else "")
    parts += ["## Reproduce", "", "```", command_line(name, quick), "```", "",
              f"{run_line}{' (quick sizes)' if quick else ''}. Plot: [{name}.png]({name}.png).", ""]
    path = out / f"{name}.md"
    with atomic_output(path, overwrite=True) as tmp:
        Path(tmp).write_text("\n".join(parts), encoding="utf-8")
    return path


def new_figure(rows: int = 1, cols: int = 1, size: tuple[float, float] = (10, 4)):
    """A matplotlib figure on the Agg back-end (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    return fig, axes


def save_figure(fig, out: Path, name: str) -> Path:
    """Save ``fig`` to ``out/NAME.png`` atomically and close it."""
    import matplotlib.pyplot as plt

    Path(out).mkdir(parents=True, exist_ok=True)
    path = Path(out) / f"{name}.png"
    fig.tight_layout()
    with atomic_output(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter an ``(H, W, C)`` image by an integer ``factor`` (keeps mean radiance)."""
    if factor <= 1:
        return np.asarray(image)
    h, w, c = image.shape
    h2, w2 = h // factor, w // factor
    x = np.asarray(image[: h2 * factor, : w2 * factor], np.float64)
    return x.reshape(h2, factor, w2, factor, c).mean(axis=(1, 3)).astype(np.float32)


def gl_context_or_skip():
    """A headless OpenGL context (the caller releases it), or :class:`Skip` when there is none."""
    from render.context import RenderError, headless_context

    try:
        return headless_context()
    except RenderError as exc:
        raise Skip(f"no OpenGL 3.3 context: {exc}") from None


def log_progress(name: str, message: str) -> None:
    print(f"[{name}] {message}", file=sys.stderr, flush=True)
