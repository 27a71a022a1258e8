"""What every experiment shares: where its rendered scenes come from, their seeds, and the job runner.

:class:`SceneSource` is the base of each experiment's config (family, trajectory, image size,
seed). Scene ``index`` of an experiment gets the seed :func:`scene_seed` derives from
``(seed, family, index, salt)`` with :class:`numpy.random.SeedSequence`; each experiment has its
own salt, so its scenes are distinct from every other experiment's and from the tables' (the
table builder derives ``(seed, family, index)`` without a salt). :func:`run_jobs` runs one job
per scene on a :class:`~geocond_core.executors.LocalExecutor` and yields the results in job
order, so a result never depends on the number of workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence, TypeVar

import numpy as np

from geocond_core.executors import LocalExecutor

__all__ = ["SceneSource", "scene_seed", "render_source_scene", "run_jobs"]

T = TypeVar("T")
R = TypeVar("R")

#: Family index of a family the renderer does not know (so its seeds differ from every known one).
_UNKNOWN_FAMILY = 99


@dataclass(frozen=True)
class SceneSource:
    """Rendered scenes of one experiment: ``family`` (renderer family), ``trajectory`` kind,
    ``width`` x ``height`` pixels, base ``seed``."""

    family: str = "outdoor"
    trajectory: str = "mixed"
    width: int = 320
    height: int = 240
    seed: int = 0


def scene_seed(source: SceneSource, index: int, salt: int) -> int:
    """Seed in ``[0, 2^31)`` of scene ``index`` of an experiment with salt ``salt``."""
    from geocond_core.data.synth import FAMILIES

    f = FAMILIES.index(source.family) if source.family in FAMILIES else _UNKNOWN_FAMILY
    return int(np.random.SeedSequence([source.seed, f, int(index), int(salt)]).generate_state(1)[0] % (2**31))


def render_source_scene(source: SceneSource, n_frames: int, index: int, salt: int) -> tuple[Any, int]:
    """Render scene ``index`` (``n_frames`` frames) of ``source``; returns ``(sequence, seed)``."""
    from geocond_core.data.synth import render_scene

    seed = scene_seed(source, index, salt)
    return render_scene(source.family, n_frames, source.trajectory, seed, source.width, source.height), seed


def run_jobs(fn: Callable[[T], R], jobs: Sequence[T], workers: int = 1, *,
             progress: Callable[[str], None] | None = None, what: str = "job") -> Iterator[R]:
    """``fn(job)`` for every job, yielded in job order (``workers`` processes; 1: in this process).

    Each finished job reports ``"<what> k/n"`` to ``progress``. Results that finish early are held
    until the ones before them are done, so consumers see the same order for any ``workers``.
    """
    jobs = list(jobs)
    say = progress or (lambda _m: None)
    held: dict[int, R] = {}
    nxt = 0
    with LocalExecutor(max(1, int(workers))) as ex:
        for i, r in ex.map_unordered(fn, jobs):
            held[i] = r
            while nxt in held:
                say(f"{what} {nxt + 1}/{len(jobs)}")
                yield held.pop(nxt)
                nxt += 1
