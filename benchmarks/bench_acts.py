"""ACTS's Kalman fitter (through pyacts) beside kfalign's fit: same telescope, same hits.

The 12-plane pixel telescope of kfalign.simulate.telescope(n_planes=12) (planes at
z = 0, 20, ..., 220 mm, 4 um resolution, x/X0 = 0.0032, 20 x 10 mm half size) is
built a second time as an ACTS TelescopeDetector; the tracks are simulated once
with kfalign.simulate (5 GeV beam, multiple scattering, no energy loss) and the
same measurements are fed to both fitters:

Three cases (issue 15): 0 T with the planes exactly normal to z; 0 T with every
plane tilted about x and y by N(0, 0.1 mrad), as planes are after an alignment (ACTS's
TelescopeDetector builds its planes exactly normal to z, so ACTS fits those hits on
the nominal planes: its navigator and stepper do the same work whatever the planes'
orientation); 2 T along y (ACTS in the same ConstantBField, kfalign with q/p fitted).

- ACTS: acts.examples.TrackFittingAlgorithm with makeKalmanFitterFunction
  (KalmanFitter, gain-matrix updater, MBF smoother, multiple scattering on,
  energy loss off, ConstantBField), run by a one-thread Sequencer. Its time
  is the Sequencer's own per-algorithm timer for TrackFittingAlgorithm (the
  conversion of the hits into ACTS containers runs as a separate algorithm and
  is not counted). The start parameters are a straight line through each
  track's first and last hit, with a wide covariance (10 mm, 0.1 rad).
- kfalign: kfalign.fit.build_detector(geo).fit(...) on the prepared arrays,
  threads=1, without and with the global covariance (global_cov=True), as in
  benchmarks/bench_fit.py; and kfalign.fit(geometry, hits) as a user calls it (the
  validation, grouping and result assembly in Python included).

Prints microseconds per track (best of --reps passes, ACTS and kfalign taking
turns) and the ratios ACTS / kfalign, and, as a check that both solved the same
problem, the agreement of the per-track chi2 and of the fitted position at the
first plane.

pyacts is a benchmark-only dependency, not installed by the Makefile:

    .venv/bin/pip install pyacts
    .venv/bin/python benchmarks/bench_acts.py [--tracks N] [--per-event M] [--reps R] [--case all|nominal|tilted|field]

Without pyacts (or where its API does not offer what is needed) the script says
so and exits 0.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

from _common import best_of, core_batch, core_fit
from kfalign import simulate as S
from kfalign.fit import FitOptions, build_detector, prepare

Z_START = -1.0  # mm, where the ACTS start parameters sit (kfalign's beam starts there too)




def import_acts():
    """(acts, acts.examples, version string) or raise ImportError with the reason."""
    import acts  # noqa: F401
    import acts.examples

    try:
        from importlib.metadata import version

        wheel = version("pyacts")
    except Exception:  # pragma: no cover - metadata missing
        wheel = "?"
    v = acts.version
    return acts, acts.examples, f"ACTS {v.major}.{v.minor}.{v.patch} (pyacts {wheel})"


# --- frames ---------------------------------------------------------------------
# kfalign's telescope: planes normal to z, local (u, v) = global (x, y).
# ACTS's TelescopeDetector builds RadialBounds(bounds[0], bounds[1]) for every
# plane (even rectangular ones), which requires bounds[0] < bounds[1]; the
# rectangle's half lengths are (bounds[0], bounds[1]) along the surface's local
# (loc0, loc1). With the planes placed along ACTS's x axis (rotDirection = 0) the
# surfaces have loc0 = -Z, loc1 = Y, normal +X. We therefore identify
#     ACTS (X, Y, Z) = (z, -x, -y)           (a proper rotation of kfalign's frame)
# so that loc0 = v (half size 10 mm) and loc1 = -u (half size 20 mm): the same
# planes, bounds and material, and tracks far from the theta = 0 pole of ACTS's
# (phi, theta) parameters.


def to_acts_dir(d):
    """kfalign direction(s) (n, 3) -> ACTS direction(s)."""
    return np.column_stack([d[:, 2], -d[:, 0], -d[:, 1]])


def check_telescope(geo):
    """The telescope's plane half sizes; the planes must be pixel planes centred on the z
    axis, normal to it within 1 mrad (ACTS's TelescopeDetector builds them exactly
    normal: a tilted telescope is timed on its nominal planes, see the module text)."""
    mods = geo.modules
    for m in mods:
        if m.measurement != "pixel" or not np.allclose(m.rotation, np.eye(3), atol=1e-3) or not np.allclose(m.position[:2], 0):
            raise ValueError("expects untilted pixel planes centred on the z axis")
        if m.bounds != mods[0].bounds or m.x_over_x0 != mods[0].x_over_x0:
            raise ValueError("expects identical planes")
    hu = float(mods[0].bounds["u"][1])
    hv = float(mods[0].bounds["v"][1])
    if not hv < hu:
        raise ValueError("the frame mapping needs half size v < u (ACTS telescope bounds[0] < bounds[1])")
    return hu, hv


def build_acts_telescope(acts, ae, geo):
    hu, hv = check_telescope(geo)
    cfg = ae.TelescopeDetector.Config()
    cfg.positions = [float(m.position[2]) for m in geo.modules]
    cfg.stereos = [0.0] * len(geo.modules)
    cfg.offsets = [0.0, 0.0]
    cfg.bounds = [hv, hu]
    # ACTS's telescope material is silicon with X0 = 93.70 mm (= kfalign's SI_X0)
    cfg.thickness = float(geo.modules[0].x_over_x0) * S.SI_X0
    cfg.rotDirection = 0  # planes along ACTS x
    cfg.surfaceType = 0  # planes
    det = ae.TelescopeDetector(cfg)
    tg = det.trackingGeometry()
    surfs = []
    tg.visitSurfaces(lambda s: surfs.append(s))
    gctx = acts.GeometryContext.dangerouslyDefaultConstruct()
    surfs.sort(key=lambda s: s.center(gctx)[0])
    if len(surfs) != len(geo.modules):
        raise RuntimeError(f"ACTS telescope has {len(surfs)} sensitive surfaces, expected {len(geo.modules)}")
    # verify the frame identification above on every surface
    for s, m in zip(surfs, geo.modules):
        o = s.center(gctx)
        g0 = s.localToGlobal(gctx, acts.Vector2(1.0, 0.0), acts.Vector3(1, 0, 0))
        g1 = s.localToGlobal(gctx, acts.Vector2(0.0, 1.0), acts.Vector3(1, 0, 0))
        e0 = np.array([g0[i] - o[i] for i in range(3)])
        e1 = np.array([g1[i] - o[i] for i in range(3)])
        if not (np.allclose([o[0], o[1], o[2]], [m.position[2], 0, 0]) and np.allclose(e0, [0, 0, -1])
                and np.allclose(e1, [0, 1, 0])):
            raise RuntimeError("unexpected ACTS telescope surface frame: " + s.toString(gctx))
    # the plane of the start parameters, oriented like the telescope planes
    rot = acts.RotationMatrix3(acts.Vector3(0, 0, -1), acts.Vector3(0, 1, 0), acts.Vector3(1, 0, 0))
    start = acts.Surface.createPlane(acts.Transform3(acts.Vector3(Z_START, 0, 0), rot),
                                     acts.RectangleBounds(1000.0, 1000.0))
    o = start.center(gctx)
    g0 = start.localToGlobal(gctx, acts.Vector2(1.0, 0.0), acts.Vector3(1, 0, 0))
    if not np.allclose([g0[i] - o[i] for i in range(3)], [0, 0, -1]):
        raise RuntimeError("unexpected orientation of the start surface")
    return det, tg, surfs, start


def start_parameters(geo, prep):
    """Straight line through each track's first and last hit, at z = Z_START, as
    ACTS bound parameters on the start plane: (loc0, loc1, phi, theta, q/p)."""
    z_mod = np.array([m.position[2] for m in geo.modules])
    a, b = prep.offsets[:-1], prep.offsets[1:] - 1
    za, zb = z_mod[prep.plane[a]], z_mod[prep.plane[b]]
    slope = (prep.m[b] - prep.m[a]) / (zb - za)[:, None]
    xy = prep.m[a] + slope * (Z_START - za)[:, None]
    d = np.column_stack([slope, np.ones(len(slope))])
    D = to_acts_dir(d / np.linalg.norm(d, axis=1)[:, None])
    phi = np.arctan2(D[:, 1], D[:, 0])
    theta = np.arccos(np.clip(D[:, 2], -1, 1))
    return np.column_stack([xy[:, 1], -xy[:, 0], phi, theta, prep.q / prep.p])


class ActsRun:
    """The ACTS side: containers per event, the fitting sequence, its timer."""

    def __init__(self, acts, ae, geo, prep, per_event):
        self.acts, self.ae = acts, ae
        self.prep = prep
        self.det, self.tg, self.surfs, self.start = build_acts_telescope(acts, ae, geo)
        self.gid = [s.geometryId for s in self.surfs]
        self.par = start_parameters(geo, prep)
        nt = len(prep.event)
        self.events = [np.arange(s, min(s + per_event, nt)) for s in range(0, nt, per_event)]
        # kfalign's field in ACTS's frame (X, Y, Z) = (z, -x, -y)
        b = np.zeros(3) if geo.field is None else np.asarray(geo.field, float)
        self.field = acts.ConstantBField(acts.Vector3(float(b[2]) * acts.UnitConstants.T,
                                                      float(-b[0]) * acts.UnitConstants.T,
                                                      float(-b[1]) * acts.UnitConstants.T))
        self.fit = ae.makeKalmanFitterFunction(
            self.tg, self.field, multipleScattering=True, energyLoss=False,
            reverseFilteringMomThreshold=0.0, reverseFilteringCovarianceScaling=1.0,
            freeToBoundCorrection=ae.FreeToBoundCorrection(False), chi2Cut=float("inf"),
            useJosephFormulation=False, level=acts.logging.WARNING)
        self.hypothesis = acts.ParticleHypothesis.pion  # kfalign's default mass for Highland

    def _feeder(self):
        acts, ae, run = self.acts, self.ae, self
        prep = self.prep

        class KfalignHits(ae.IAlgorithm):
            """kfalign's hits -> MeasurementContainer, ProtoTracks, start tracks."""

            def __init__(self):
                ae.IAlgorithm.__init__(self, "KfalignHits", acts.logging.WARNING)
                self.meas = ae.WriteDataHandle(self, ae.MeasurementContainer, "OutputMeasurements")
                self.meas.initialize("measurements")
                self.proto = ae.WriteDataHandle(self, ae.ProtoTrackContainer, "OutputProtoTracks")
                self.proto.initialize("prototracks")
                self.seeds = ae.WriteDataHandle(self, ae.ConstTrackContainer, "OutputStartTracks")
                self.seeds.initialize("start_tracks")

            def execute(self, ctx):
                mc = ae.MeasurementContainer()
                protos = ae.ProtoTrackContainer()
                tc = ae.TrackContainer()
                k = 0
                for t in run.events[ctx.eventNumber]:
                    pt = ae.ProtoTrack()
                    for h in range(prep.offsets[t], prep.offsets[t + 1]):
                        u, v = prep.m[h]
                        su, sv = prep.sigma[h]
                        # (loc0, loc1) = (v, -u); diagonal variances
                        mc.emplaceMeasurement(run.gid[prep.plane[h]], [0, 1], [float(v), float(-u)],
                                              [float(sv * sv), float(su * su)])
                        pt.append(k)
                        k += 1
                    protos.append(pt)
                    tr = tc.makeTrack()
                    p = run.par[t]
                    tr.parameters = acts.BoundVector(float(p[0]), float(p[1]), float(p[2]), float(p[3]),
                                                     float(p[4]), 0.0)
                    tr.referenceSurface = run.start
                    tr.particleHypothesis = run.hypothesis
                self.meas(ctx, mc)
                self.proto(ctx, protos)
                self.seeds(ctx, tc.makeConst())
                return ae.ProcessCode.SUCCESS

        return KfalignHits()

    def _collector(self, out):
        acts, ae = self.acts, self.ae

        class Collect(ae.IAlgorithm):
            def __init__(self):
                ae.IAlgorithm.__init__(self, "CollectTracks", acts.logging.WARNING)
                self.tracks = ae.ReadDataHandle(self, ae.ConstTrackContainer, "InputTracks")
                self.tracks.initialize("fitted_tracks")

            def execute(self, ctx):
                tc = self.tracks(ctx.eventStore)
                out[ctx.eventNumber] = (np.array(tc.chi2, float), np.array(tc.ndf), np.array(tc.parameters, float))
                return ae.ProcessCode.SUCCESS

        return Collect()

    def run_once(self):
        """One pass over all events; returns (seconds in TrackFittingAlgorithm, results)."""
        acts, ae = self.acts, self.ae
        out = {}
        with tempfile.TemporaryDirectory(prefix="kfalign_bench_acts_") as tmp:
            s = ae.Sequencer(events=len(self.events), numThreads=1, outputDir=tmp,
                             logLevel=acts.logging.WARNING, trackFpes=False)
            s.addAlgorithm(self._feeder())
            s.addAlgorithm(ae.TracksToParameters(level=acts.logging.WARNING, inputTracks="start_tracks",
                                                 outputTrackParameters="start_parameters"))
            # no smearing: only attaches the start covariance (diagonal, these sigmas)
            s.addAlgorithm(ae.TrackParameterSmearing(
                level=acts.logging.WARNING, inputTrackParameters="start_parameters",
                outputTrackParameters="initial_parameters", randomNumbers=ae.RandomNumbers(seed=1),
                sigmaLoc0=0.0, sigmaLoc0PtA=0.0, sigmaLoc1=0.0, sigmaLoc1PtA=0.0, sigmaPhi=0.0,
                sigmaTheta=0.0, sigmaPtRel=0.0, sigmaTime=0.0,
                initialSigmas=[10.0, 10.0, 0.1, 0.1, 0.1, 1.0], initialSigmaPtRel=0.0,
                initialSigmaQoverPt=0.0, initialVarInflation=[1.0] * 6))
            s.addAlgorithm(ae.TrackFittingAlgorithm(
                level=acts.logging.WARNING, inputMeasurements="measurements", inputProtoTracks="prototracks",
                inputInitialTrackParameters="initial_parameters", inputClusters="", outputTracks="fitted_tracks",
                pickTrack=-1, fit=self.fit, calibrator=ae.makePassThroughCalibrator(), linkForward=False,
                referenceSurface=self.surfs[0]))  # fitted parameters at the first plane, as kfalign's state
            s.addAlgorithm(self._collector(out))
            s.run()
            t_fit = read_timing(os.path.join(tmp, "timing.csv"), "TrackFittingAlgorithm")
        return t_fit, out


def read_timing(path, name):
    """time_total_s of one algorithm from the Sequencer's timing.csv."""
    with open(path) as f:
        head = f.readline().strip().split(",")
        i_id, i_tot = head.index("identifier"), head.index("time_total_s")
        for line in f:
            row = line.strip().split(",")
            if len(row) > i_tot and row[i_id].endswith(name):
                return float(row[i_tot])
    raise RuntimeError(f"{name} not in {path}")


def tilted(geo, sigma=1e-4, seed=3):
    """The same telescope with every plane rotated about x and y by N(0, sigma) rad (as
    planes are after an alignment)."""
    rng = np.random.default_rng(seed)
    for m in geo.modules:
        ax, by = rng.normal(0.0, sigma, 2)
        m.rotation = S.rot_y(by) @ S.rot_x(ax) @ m.rotation
    return geo


CASES = [
    ("0 T, planes normal to z", lambda: S.telescope(n_planes=12)),
    ("0 T, planes tilted by 0.1 mrad", lambda: tilted(S.telescope(n_planes=12))),
    ("2 T (along y)", lambda: S.telescope(n_planes=12, field=(0.0, 2.0, 0.0))),
]


def run_case(acts, ae, acts_version, label, geo, a):
    import kfalign

    hits, _ = S.simulate_tracks(geo, a.tracks, seed=a.seed)
    prep = prepare(geo, hits, FitOptions())
    nt = len(prep.event)
    args = core_batch((prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q))
    try:
        run = ActsRun(acts, ae, geo, prep, a.per_event)
        t_acts, acts_out = run.run_once()  # warm-up, and the setup check
    except (AttributeError, TypeError, ValueError, RuntimeError) as e:
        print(f"bench_acts: the pyacts API did not allow the comparison ({acts_version}): "
              f"{type(e).__name__}: {e}")
        return None
    det = build_detector(geo)
    out = core_fit(det, args, threads=1)
    core_fit(det, args, threads=1, global_cov=True)
    kfalign.fit(geo, hits, threads=1)
    # interleaved passes, best of each: a load change on the (shared) machine then
    # hits both fitters alike instead of one of them
    t_acts = t_fit = t_gc = t_api = np.inf
    for _ in range(a.reps):
        t, acts_out = run.run_once()
        t_acts = min(t_acts, t)
        t_fit = min(t_fit, best_of(lambda: core_fit(det, args, threads=1), 1))
        t_gc = min(t_gc, best_of(lambda: core_fit(det, args, threads=1, global_cov=True), 1))
        t_api = min(t_api, best_of(lambda: kfalign.fit(geo, hits, threads=1), 1))

    sites = float(np.mean(np.diff(prep.offsets)))
    niter = float(np.mean(out["niter"]))
    print(f"\n{label}: 12-plane pixel telescope, {nt} tracks (5 GeV beam, {sites:.1f} hits each), the same hits "
          f"in both,")
    print(f"one thread each, us per track (best of {a.reps} interleaved passes); {acts_version}")
    hdr = f"{'fitter':56s} {'us/track':>9s} {'ACTS / this':>12s}"
    print(hdr)
    print("-" * len(hdr))
    rows = [
        ("ACTS KalmanFitter + MBF smoother (TrackFittingAlg.)", t_acts),
        (f"kfalign Detector.fit on prepared arrays ({niter:.2f} passes)", t_fit),
        ("kfalign Detector.fit + global covariance", t_gc),
        ("kfalign.fit(geometry, hits), as a user calls it", t_api),
    ]
    for name, t in rows:
        print(f"{name:56s} {1e6 * t / nt:9.2f} {t_acts / t:11.1f}x")

    # same problem? per-track chi2 and the fitted position at the first plane
    ev = sorted(acts_out)
    chi2 = np.concatenate([acts_out[e][0] for e in ev])
    ndf = np.concatenate([acts_out[e][1] for e in ev])
    par = np.concatenate([acts_out[e][2] for e in ev])
    kchi2, kndf = np.asarray(out["chi2"]), np.asarray(out["ndf"])
    ok = np.asarray(out["status"]) == 0
    print(f"fitted: ACTS {len(chi2)}/{nt}, kfalign {int(ok.sum())}/{nt}")
    if len(chi2) == nt:
        rel = np.abs(chi2 - kchi2) / np.maximum(kchi2, 1e-12)
        at0 = ok & (np.abs(np.asarray(out["z"]) - geo.modules[0].position[2]) < 1e-6)  # state at plane 0
        st = np.asarray(out["state"])
        dx = par[at0, 1] + st[at0, 0]  # loc1 = -x
        dy = par[at0, 0] - st[at0, 1]  # loc0 = y
        print(f"chi2 ACTS vs kfalign: median |rel. diff| {np.median(rel):.1e}, max {np.max(rel):.1e}; "
              f"mean chi2/ndf {np.mean(chi2 / (ndf - len(st[0]))):.3f} vs {np.mean(kchi2 / kndf):.3f}")
        print(f"position at the first plane, ACTS - kfalign: rms {1e6 * np.sqrt(np.mean(dx**2)):.2f} nm (x), "
              f"{1e6 * np.sqrt(np.mean(dy**2)):.2f} nm (y) over {int(at0.sum())} tracks")
    return t_acts / nt, t_fit / nt, t_api / nt


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracks", type=int, default=20000)
    ap.add_argument("--per-event", type=int, default=500, help="tracks per ACTS event")
    ap.add_argument("--reps", type=int, default=5, help="best of this many (interleaved) passes")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--case", choices=["all", "nominal", "tilted", "field"], default="all")
    a = ap.parse_args()

    try:
        acts, ae, acts_version = import_acts()
    except (ImportError, OSError) as e:  # not installed, or its libraries do not load here
        print(f"bench_acts: pyacts is not available ({e}); install it with `.venv/bin/pip install pyacts`.")
        print("bench_acts: skipped, no ACTS figures.")
        return 0
    keys = {"nominal": 0, "tilted": 1, "field": 2}
    cases = CASES if a.case == "all" else [CASES[keys[a.case]]]
    summary = []
    for label, make in cases:
        r = run_case(acts, ae, acts_version, label, make(), a)
        if r is None:
            print("bench_acts: skipped, no ACTS figures (see benchmarks/README.md).")
            return 0
        summary.append((label, *r))
    print("\nsummary (us per track, one thread):")
    print(f"{'case':34s} {'ACTS':>8s} {'Detector.fit':>13s} {'ratio':>7s} {'kfalign.fit':>12s} {'ratio':>7s}")
    for label, ta, tf, tp in summary:
        print(f"{label:34s} {1e6 * ta:8.2f} {1e6 * tf:13.2f} {ta / tf:6.1f}x {1e6 * tp:12.2f} {ta / tp:6.1f}x")
    print("ACTS: 6 bound parameters, SympyStepper (RK4) + Navigator in a ConstantBField, Highland scattering on the")
    print("      plane material, no energy loss; its time is the Sequencer's timer of TrackFittingAlgorithm (hit")
    print("      conversion excluded). Its telescope planes are exactly normal to z: in the tilted case it fits the")
    print("      tilted telescope's hits on the nominal planes (the same work for its navigator and stepper).")
    print("kfalign: 4-parameter straight-line state at 0 T, 5-parameter state with q/p in the field; Detector.fit on")
    print("      prepared arrays, and kfalign.fit with the validation, grouping and result assembly; threads=1.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
