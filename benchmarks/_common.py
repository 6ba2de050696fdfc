"""Shared pieces of the benchmark scripts (run them from the repository root)."""
import time


def best_of(fn, reps=3):
    """The fastest of `reps` runs of fn(), in seconds (the least disturbed on a shared machine)."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def core_batch(args):
    """The core's track batch from (plane, m, sigma, offsets, p, q), built once and reused
    (or the arrays themselves for a build from before the `TrackBatch` bindings, so that
    a before/after comparison runs the same script: PYTHONPATH=<old checkout>/python)."""
    import numpy as np
    from kfalign import _core

    if not hasattr(_core, "TrackBatch"):
        return tuple(args)
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    i = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
    plane, m, sigma, off, p, q = args
    return _core.TrackBatch(i(plane), f(m), f(sigma), i(off), f(p), f(q))


def core_fit(det, batch, **kw):
    """det.fit on a `core_batch`."""
    return det.fit(*batch, **kw) if isinstance(batch, tuple) else det.fit(batch, **kw)


def core_accumulate(det, batch, spec, n_par, gradient="marginal", **kw):
    """det.accumulate on a `core_batch` with the spec arrays (plane_alignable, frame_origin,
    frame_axes, par_index)."""
    from kfalign import _core

    if isinstance(batch, tuple):
        try:
            return det.accumulate(*batch, *spec, n_par, gradient=gradient, **kw)
        except TypeError as e:
            if "gradient" not in str(e):
                raise
            # a build from before issue 11 has no gradient option: its one gradient is `fixed`
            return det.accumulate(*batch, *spec, n_par, **kw)
    return det.accumulate(batch, _core.AlignSpec(*spec, n_par, gradient=gradient), **kw)
