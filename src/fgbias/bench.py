"""``fgbias bench``: the project's benchmark, one section per pipeline stage.

Each stage module exposes ``bench.run(quick: bool) -> dict`` (timings in seconds); this module
collects them with the machine's description. Speed is measured here, never asserted in tests.
"""

from __future__ import annotations

import importlib
import os
import platform
import time

from fgbias import __version__
from fgbias.threads import available_cores

SECTIONS = {
    "sky": "fgbias.sky.bench",
    "separation": "fgbias.separation.bench",
    "likelihood": "fgbias.likelihood.bench",
    "likelihood32": "fgbias.likelihood.bench:run_nside32",
    "study": "fgbias.study.bench",
}


def machine() -> dict:
    from threadpoolctl import threadpool_info

    blas = [{k: d.get(k) for k in ("internal_api", "num_threads", "architecture", "version")} for d in threadpool_info()]
    return {"cores": available_cores(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "blas": blas, "fgbias": __version__}


def run_bench(sections: list[str] | None = None, quick: bool = False, progress: bool = True) -> dict:
    from fgbias.errors import ConfigError

    # likelihood32 (Nside 32, minutes) only when asked for
    names = [n for n in SECTIONS if n != "likelihood32"] if sections is None else sections
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise ConfigError(f"unknown bench section {unknown[0]!r}: choose from {', '.join(SECTIONS)}")
    out: dict = {"machine": machine(), "quick": quick}
    for name in names:
        module, _, func = SECTIONS[name].partition(":")
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError:
            out[name] = {"skipped": "stage not available"}
            continue
        if progress:
            print(f"bench: {name} ...", flush=True)
        t0 = time.perf_counter()
        out[name] = getattr(mod, func or "run")(quick=quick)
        out[name]["section_wall_s"] = time.perf_counter() - t0
    return out


def format_bench(result: dict) -> str:
    lines = []
    for name, sec in result.items():
        if name in ("machine", "quick"):
            continue
        lines.append(f"[{name}]")
        for k, v in _flatten(sec):
            lines.append(f"  {k:48s} {v:.4g}" if isinstance(v, float) else f"  {k:48s} {v}")
    return "\n".join(lines)


def _flatten(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v
