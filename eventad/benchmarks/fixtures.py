"""The inputs benchmarks run on when the user gives none: a random-init bundle of a built-in
config and simulated clips. One way to make each, used by every `eventad bench` kind, bench/
and the tests; each is made once per folder (a second call reuses what is there).

Nothing is downloaded: the bundle is `eventad export --random-init --seed N` (export needs the
``export`` extra: torch), the clips are the simulator's (`eventad simulate`).
"""

from __future__ import annotations

from pathlib import Path


def random_init_bundle(config: str, folder: str | Path, *, seed: int = 0) -> Path:
    """``folder/bundle-<config>``: a built-in config exported from seeded random init (made
    once; an existing bundle there is reused)."""
    from eventad.export.exporter import export_bundle
    from eventad.runtime.core.config import load_config

    out = Path(folder) / f"bundle-{config}"
    if not (out / "manifest.json").is_file():
        export_bundle(load_config(config), out, seed=seed, overwrite=True)
    return out


def simulated_clip(
    out: str | Path,
    *,
    scenario: str = "rush-out",
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    n_frames: int = 60,
    fps: float = 20.0,
) -> Path:
    """The clip folder ``out`` (`eventad simulate` options; made once: an existing clip there is
    reused)."""
    from eventad.sim.writer import ClipOptions, simulate_clip, write_clip

    out = Path(out)
    if not (out / "clip.json").is_file():
        opts = ClipOptions(scenario, seed, n_frames=n_frames, fps=fps, width=width, height=height)
        write_clip(simulate_clip(opts), out, overwrite=True)
    return out
