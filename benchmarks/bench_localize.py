"""``Localizer.localize`` on one core, and its verification and pose against bare OpenCV.

One run, medians (the machine is shared), the whole measuring part pinned to one CPU
(``sched_setaffinity``; ``--no-pin``: not) with one BLAS/OpenMP thread (threadpoolctl),
one faiss thread and ``cv2.setNumThreads(1)``; the process' CPU time over wall time is
printed to show that at most one core was busy:

- a warm ``localize`` of a 1024x768 photo with the shortlist at 50: total and per stage
  (features, shortlist, verification, pose) (bar: total at most 0.5 s);
- verification per candidate on the shortlists' (photo, candidate) pairs: perloc's
  ``match_descriptors`` (faiss kNN, ratio 0.85, mutual check) + ``verify_2d`` (OpenCV
  USAC MAGSAC++ fundamental) vs bare OpenCV: ``BFMatcher(NORM_L2).knnMatch`` + the same
  ratio test + the cross check with ``BFMatcher.match`` + ``findFundamentalMat`` FM_RANSAC
  3 px, 0.999 (bar: perloc within 1.5x); the same descriptors for both (the photo's
  rootSIFT capped at ``query_features``, the candidates' stored features capped at
  ``database_features``), the same gate (RANSAC from 12 matches on);
- the pose of a place's pooled 2D-3D matches (those ``localize`` hands to
  ``estimate_pose``): pycolmap with an unknown focal length (what perloc does) and a known
  one, vs ``cv2.solvePnPRansac`` (P3P, at most 10,000 iterations, 8 px, 0.999) with the
  known focal length (the photo's true field of view).

The dataset: a small demo city (1x1 blocks, 3 captures, 816 views at 640x480) crawled,
featured, encoded (FV128) and trained into benchmarks/.cache/localize on first use, a few
minutes on 2 cores, reused after; ``--dataset`` (or PERLOC_BENCH_DATASET) points at
another dataset folder with ``models/fv128`` whose city folder (``city.json``) is its
sibling ``city/``, e.g. a ``make demo`` output. The photos are rendered from that city
with ``City.queries(size=(1024, 768), pano_width=4096)`` (real renders, not upscaled) and
cached in benchmarks/.cache/localize/photos/.

    python benchmarks/bench_localize.py [--dataset DIR] [--photos 6] [--repeat 2]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import hashlib
import json
import os
import statistics
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("PYTHONUNBUFFERED", "1")

import cv2  # noqa: E402
import faiss  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import perloc.localize.localizer as localizer_module  # noqa: E402
from perloc.features.matching import match_descriptors  # noqa: E402
from perloc.layout import FEATURES, MANIFEST, MODELS  # noqa: E402
from perloc.localize.config import LocalizeConfig  # noqa: E402
from perloc.localize.localizer import Localizer  # noqa: E402
from perloc.localize.pose import PoseConfig, estimate_pose, focal_from_fov, verify_2d  # noqa: E402

CACHE = Path(__file__).resolve().parent / ".cache" / "localize"
SIZE = (1024, 768)
SHORTLIST = 50
RATIO = 0.85


# -- the dataset ----------------------------------------------------------------------

def build(out: Path) -> Path:
    """The small demo city crawled, featured, encoded and trained in ``out``; resumable."""
    from perloc.features.encode import encode_dataset
    from perloc.features.encoding_folder import Encoding
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.methods import parse_method
    from perloc.learn.negatives import NegativeConfig
    from perloc.learn.train import TrainConfig, train
    from perloc.pipeline.demo import DEMO_VIEWS, run_demo
    from perloc.sim.city import CityConfig

    t0 = time.perf_counter()
    print(f"building the benchmark's dataset in {out} (once; a few minutes) ...", flush=True)
    dataset = run_demo(out, CityConfig(seed=0, blocks=(1, 1)), zoom=2, views=DEMO_VIEWS)
    root, names = list_images(dataset)
    print(extract_features(root, names, dataset / FEATURES, n_workers=2, progress=False))
    enc = Encoding.of(dataset, "fv128")
    if not (enc.exists and enc.has_encoder):
        encode_dataset(dataset, parse_method("fv128"), sample_images=600, per_image=150,
                       progress=False)
    # the city is 80 m x 64 m: the demo's 40 m negative radius would leave few negatives
    config = TrainConfig(negatives=NegativeConfig(radius=30.0, count=50), pvalue_k=300,
                         use_positives=False)
    train(Encoding.of(dataset, "fv128"), dataset / MODELS / "fv128", config, n_workers=2,
          progress=False)
    seconds = time.perf_counter() - t0
    (out / "build.json").write_text(json.dumps({"seconds": round(seconds, 1)}))
    print(f"built in {seconds:.0f} s", flush=True)
    return dataset


def dataset_folder(arg: str | None) -> tuple[Path, str]:
    """The dataset to use and where it came from."""
    if arg or os.environ.get("PERLOC_BENCH_DATASET"):
        path = Path(arg or os.environ["PERLOC_BENCH_DATASET"])
        return path, f"{path} (given)"
    dataset = CACHE / "dataset"
    if (dataset / MODELS / "fv128" / MANIFEST).is_file():
        built = CACHE / "build.json"
        note = (f", built in {json.loads(built.read_text())['seconds']:.0f} s"
                if built.is_file() else "")
        return dataset, f"{dataset} (cached{note})"
    build(CACHE)
    seconds = json.loads((CACHE / "build.json").read_text())["seconds"]
    return dataset, f"{dataset} (built now in {seconds:.0f} s)"


def photos(dataset: Path, n: int) -> list[tuple[str, np.ndarray, float]]:
    """(name, BGR 1024x768 photo, true horizontal fov) of ``n`` photos of the city."""
    from perloc.sim.build import load_city

    city, _ = load_city(dataset.parent / "city")
    c = json.loads(json.dumps(city.config.to_json()))  # as it reads back
    key = hashlib.sha1(json.dumps(c, sort_keys=True).encode()).hexdigest()[:12]
    folder = CACHE / "photos" / f"{SIZE[0]}x{SIZE[1]}_{key}"
    truth = folder / "photos.json"
    known = json.loads(truth.read_text()) if truth.is_file() else {}
    if known.get("city") != c or len(known.get("photos", [])) < n:
        print(f"rendering {n} {SIZE[0]}x{SIZE[1]} photos of the city (4096-px panoramas) ...",
              flush=True)
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for q in city.queries(n, size=SIZE, pano_width=4096):
            cv2.imwrite(str(folder / f"{q.name}.png"), q.image)
            rows.append({"name": q.name, "fov": q.fov})
        truth.write_text(json.dumps({"city": c, "photos": rows}))
        known = json.loads(truth.read_text())
    return [(r["name"], cv2.imread(str(folder / f"{r['name']}.png")), r["fov"])
            for r in known["photos"][:n]]


# -- one core ---------------------------------------------------------------------------

def one_core(pin: bool = True) -> str:
    pinned = "not pinned"
    if pin and hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        pinned = f"pinned to CPU {cpu} (sched_setaffinity)"
    threadpool_limits(1)
    faiss.omp_set_num_threads(1)
    cv2.setNumThreads(1)
    return (f"one core: {pinned}, BLAS/OpenMP 1 thread (threadpoolctl), faiss omp 1, "
            "cv2.setNumThreads(1)")


# -- verification: perloc vs OpenCV -----------------------------------------------------

def perloc_verify(pairs, config: LocalizeConfig) -> tuple[list[tuple[int, int]], float]:
    """(matches, inliers) per pair, and the seconds spent in the fundamental matrices."""
    out, ransac = [], 0.0
    gate = config.pose.min_inliers
    for qxy, qdesc, dxy, ddesc in pairs:
        m = match_descriptors(qdesc, ddesc, config.match)
        inl = 0
        if len(m) >= gate:
            t0 = time.perf_counter()
            mask = verify_2d(qxy[m[:, 0]], dxy[m[:, 1]], max_error=config.verify_error,
                             min_inliers=gate)
            ransac += time.perf_counter() - t0
            inl = int(mask.sum()) if mask is not None else 0
        out.append((len(m), inl))
    return out, ransac


def opencv_verify(pairs, config: LocalizeConfig, bf) -> tuple[list[tuple[int, int]], float]:
    out, ransac = [], 0.0
    gate = config.pose.min_inliers
    for qxy, qdesc, dxy, ddesc in pairs:
        knn = bf.knnMatch(qdesc, ddesc, k=2)
        good = [p[0] for p in knn if len(p) == 2 and p[0].distance < RATIO * p[1].distance]
        rows = np.array([g.queryIdx for g in good], np.int64)
        cols = np.array([g.trainIdx for g in good], np.int64)
        if len(rows):  # cross check: the matched database descriptors' nearest query ones
            back = bf.match(ddesc[cols], qdesc)
            ok = np.array([b.trainIdx for b in back], np.int64) == rows
            rows, cols = rows[ok], cols[ok]
        inl = 0
        if len(rows) >= gate:
            t0 = time.perf_counter()
            _, mask = cv2.findFundamentalMat(qxy[rows], dxy[cols], cv2.FM_RANSAC,
                                             config.verify_error, 0.999)
            ransac += time.perf_counter() - t0
            inl = int(mask.sum()) if mask is not None and mask.sum() >= gate else 0
        out.append((len(rows), inl))
    return out, ransac


# -- pose: pycolmap vs OpenCV -----------------------------------------------------------

def record_poses(loc: Localizer, image: np.ndarray) -> list[tuple]:
    """The (points2d, points3d, width, height) handed to ``estimate_pose`` by one
    ``localize`` (the places' pooled inlier matches)."""
    calls = []
    original = localizer_module.estimate_pose

    def recording(points2d, points3d, width, height, *rest):
        calls.append((np.array(points2d, np.float64), np.array(points3d, np.float64),
                      width, height))
        return original(points2d, points3d, width, height, *rest)

    localizer_module.estimate_pose = recording
    try:
        loc.localize(image)
    finally:
        localizer_module.estimate_pose = original
    return calls


def opencv_pnp(points2d, points3d, width, height, focal, config: PoseConfig):
    k = np.array([[focal, 0, width / 2 - 0.5], [0, focal, height / 2 - 0.5], [0, 0, 1]])
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points3d, points2d, k, None, iterationsCount=10000,
        reprojectionError=config.max_error, confidence=0.999, flags=cv2.SOLVEPNP_P3P)
    if not ok or inliers is None or not np.isfinite(tvec).all():
        return None, 0
    r, _ = cv2.Rodrigues(rvec)
    return -r.T @ tvec.ravel(), len(inliers)


def timed(fn, repeat: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", help="a dataset folder with models/fv128 (default: the "
                    "benchmark's own, built into benchmarks/.cache/localize)")
    ap.add_argument("--photos", type=int, default=6, help="1024x768 photos localized")
    ap.add_argument("--repeat", type=int, default=2, help="timed localizations per photo")
    ap.add_argument("--verify-repeat", type=int, default=5)
    ap.add_argument("--skip-pose", action="store_true")
    ap.add_argument("--no-pin", action="store_true", help="one thread, but on any CPU")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    dataset, origin = dataset_folder(args.dataset)
    shots = photos(dataset, args.photos)
    load = os.getloadavg()[0]
    core = one_core(not args.no_pin)
    print(core)

    # 1. warm localize
    t0 = time.perf_counter()
    loc = Localizer(dataset / MODELS / "fv128", LocalizeConfig(shortlist=SHORTLIST))
    t_load = time.perf_counter() - t0
    cfg = loc.config
    loc.localize(shots[0][1])  # warm-up: caches, depth models, faiss and OpenCV setup
    runs, answers, cpu_runs = [], {}, []
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(args.repeat):
        for name, image, _fov in shots:
            t0, c0 = time.perf_counter(), time.process_time()
            a = loc.localize(image, name)
            runs.append((time.perf_counter() - t0, a.timings))
            cpu_runs.append(time.process_time() - c0)
            answers[name] = a
    busy = (time.process_time() - cpu) / (time.perf_counter() - wall)  # > 1: threads
    total = statistics.median(t for t, _ in runs)
    total_cpu = statistics.median(cpu_runs)
    stages = {s: statistics.median(t[s] for _, t in runs if s in t)
              for s in ("features", "shortlist", "verification", "pose")}
    n_db = len(loc.model.database)
    verified = statistics.median(len(a.supports) for a in answers.values())
    print(f"dataset: {origin}, {n_db} views, model fv128 ({t_load:.1f} s to load)")
    print(f"warm localize, {SIZE[0]}x{SIZE[1]}, shortlist {cfg.shortlist}, {len(runs)} runs "
          f"of {len(shots)} photos: median {total:.3f} s (bar 0.5 s), CPU time "
          f"{total_cpu:.3f} s: "
          + ", ".join(f"{s} {v * 1e3:.0f} ms" for s, v in stages.items())
          + f"; median {verified:.0f} views verified, answers: "
          + ", ".join(f"{a.position_source}" for a in answers.values())
          + f"; process CPU time / wall time {busy:.2f} (<= 1: at most one core busy; "
          "below: the machine's other work took some of it)")

    # 2. verification per candidate, the same pairs for both
    from perloc.features.sift import extract

    pairs, n_query = [], []
    for name, image, _fov in shots:
        kps, desc = extract(image, loc.sift)
        qxy = np.ascontiguousarray(kps[: cfg.query_features, :2], np.float64)
        qdesc = np.ascontiguousarray(desc[: cfg.query_features], np.float32)
        n_query.append(len(qdesc))
        for j in answers[name].shortlist:
            k, d = loc.features.get(loc.model.database.names[j])
            m = cfg.database_features
            pairs.append((qxy, qdesc, np.ascontiguousarray(k[:m, :2], np.float64),
                          np.ascontiguousarray(d[:m], np.float32)))
    n_db_desc = statistics.median(len(p[3]) for p in pairs)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    perloc_verify(pairs[:5], cfg)
    opencv_verify(pairs[:5], cfg, bf)
    t_ours, t_cv, r_ours, r_cv = [], [], [], []
    ours_counts = cv_counts = None
    for r in range(args.verify_repeat):  # alternated, so that the machine's noise hits both
        order = ("perloc", "opencv") if r % 2 == 0 else ("opencv", "perloc")
        for who in order:
            t0 = time.perf_counter()
            if who == "perloc":
                ours_counts, ransac = perloc_verify(pairs, cfg)
                t_ours.append((time.perf_counter() - t0) / len(pairs))
                r_ours.append(ransac / len(pairs))
            else:
                cv_counts, ransac = opencv_verify(pairs, cfg, bf)
                t_cv.append((time.perf_counter() - t0) / len(pairs))
                r_cv.append(ransac / len(pairs))
    v_ours, v_cv = statistics.median(t_ours), statistics.median(t_cv)
    # the split of each total: the median repetition's fundamental-matrix share
    f_ours = r_ours[int(np.argsort(t_ours)[len(t_ours) // 2])]
    f_cv = r_cv[int(np.argsort(t_cv)[len(t_cv) // 2])]
    mo, io = np.mean(ours_counts, axis=0)
    mc, ic = np.mean(cv_counts, axis=0)
    vo = sum(i > 0 for _, i in ours_counts)
    vc = sum(i > 0 for _, i in cv_counts)
    # the verification stage of localize, per candidate (with reading the stored features
    # and the candidates' 3D points)
    stage_per = statistics.median(t["verification"] / cfg.shortlist for _, t in runs)
    print(f"verification per candidate, {len(pairs)} pairs ({len(shots)} photos x "
          f"{cfg.shortlist}; median {statistics.median(n_query):.0f} query x "
          f"{n_db_desc:.0f} candidate descriptors): perloc match_descriptors + verify_2d "
          f"{v_ours * 1e3:.2f} ms, OpenCV BFMatcher knn + ratio + cross check + FM_RANSAC "
          f"{v_cv * 1e3:.2f} ms: ratio perloc / OpenCV {v_ours / v_cv:.2f}x (bar 1.5x); "
          f"matching {(v_ours - f_ours) * 1e3:.2f} vs {(v_cv - f_cv) * 1e3:.2f} ms, "
          f"fundamental matrix {f_ours * 1e3:.2f} vs {f_cv * 1e3:.2f} ms (perloc MAGSAC++ "
          f"max 2000 iterations, OpenCV FM_RANSAC max 1000); "
          f"matches per pair {mo:.1f} vs {mc:.1f}, inliers {io:.1f} vs {ic:.1f}, pairs "
          f"with >= {cfg.pose.min_inliers} inliers {vo} vs {vc}; localize's whole "
          f"verification stage {stage_per * 1e3:.2f} ms per candidate")

    # 3. the pose of the pooled matches
    pose_rows = None
    if not args.skip_pose:
        calls = []
        for _name, image, fov in shots:
            calls += [(*c, fov) for c in record_poses(loc, image)]
        rows = []  # (found, t unknown, t known, t opencv, inliers u, inliers cv, distance)
        for p2, p3, w, h, fov in calls:
            known_cfg = replace(cfg.pose, fov=fov)
            t_u, pose_u = timed(lambda p2=p2, p3=p3, w=w, h=h:
                                estimate_pose(p2, p3, w, h, cfg.pose), 3)
            t_k, pose_k = timed(lambda p2=p2, p3=p3, w=w, h=h, c=known_cfg:
                                estimate_pose(p2, p3, w, h, c), 3)
            f = focal_from_fov(w, fov)
            t_o, (centre, n_in) = timed(lambda p2=p2, p3=p3, w=w, h=h, f=f:
                                        opencv_pnp(p2, p3, w, h, f, cfg.pose), 3)
            found = pose_u is not None
            far = (float(np.linalg.norm(pose_k.centre - centre))
                   if pose_k is not None and n_in >= cfg.pose.min_inliers else float("nan"))
            rows.append((found, t_u, t_k, t_o, pose_u.n_inliers if found else 0, n_in, far,
                         len(p2)))
        posed = [r for r in rows if r[0]]
        if posed:
            p_u, p_k, p_o = (statistics.median(r[k] for r in posed) for k in (1, 2, 3))
            pose_rows = (p_u, p_k, p_o)
            a_u, a_k, a_o = (statistics.median(r[k] for r in rows) for k in (1, 2, 3))
            print(f"pose of a place's pooled 2D-3D matches (what localize hands to "
                  f"estimate_pose), {len(posed)} of {len(calls)} calls give a pose "
                  f"(median {statistics.median(r[7] for r in posed):.0f} matches): pycolmap "
                  f"unknown focal {p_u * 1e3:.1f} ms, known focal {p_k * 1e3:.1f} ms, "
                  f"cv2.solvePnPRansac P3P known focal {p_o * 1e3:.1f} ms: ratio "
                  f"{p_u / p_o:.1f}x (unknown) / {p_k / p_o:.1f}x (known); inliers "
                  f"{statistics.median(r[4] for r in posed):.0f} vs "
                  f"{statistics.median(r[5] for r in posed):.0f}, centres (known focal) "
                  f"{np.nanmedian([r[6] for r in posed]):.2f} m apart; over all calls "
                  f"(failures run RANSAC to its limit): {a_u * 1e3:.1f} / {a_k * 1e3:.1f} / "
                  f"{a_o * 1e3:.1f} ms")
        else:
            print(f"pose: none of the {len(calls)} pooled pose calls gave a pose")

    print()
    print(f"bench_localize: {os.cpu_count()} cores, shared machine (load average "
          f"{load:.1f} at the start), medians; {core}")
    print(f"dataset: {origin}")
    w = 46
    print(f"{'':{w}}{'perloc':>10}{'peer':>10}{'ratio':>8}  bar")
    print(f"{f'warm localize {SIZE[0]}x{SIZE[1]}, shortlist {SHORTLIST}':{w}}"
          f"{total * 1e3:>8.0f}ms{'':>18}  <= 500 ms")
    print(f"{'  its CPU time (one thread)':{w}}{total_cpu * 1e3:>8.0f}ms")
    for s, v in stages.items():
        print(f"{'  ' + s:{w}}{v * 1e3:>8.0f}ms")
    print(f"{'verification per candidate (peer: OpenCV)':{w}}{v_ours * 1e3:>8.2f}ms"
          f"{v_cv * 1e3:>8.2f}ms{v_ours / v_cv:>7.2f}x  <= 1.5x")
    print(f"{'  matching':{w}}{(v_ours - f_ours) * 1e3:>8.2f}ms{(v_cv - f_cv) * 1e3:>8.2f}ms"
          f"{(v_ours - f_ours) / (v_cv - f_cv):>7.2f}x")
    print(f"{'  fundamental matrix':{w}}{f_ours * 1e3:>8.2f}ms{f_cv * 1e3:>8.2f}ms"
          f"{f_ours / f_cv:>7.2f}x")
    print(f"{'  matches per pair':{w}}{mo:>10.1f}{mc:>10.1f}")
    print(f"{'  inliers per pair':{w}}{io:>10.1f}{ic:>10.1f}")
    if pose_rows is not None:
        p_u, p_k, p_o = pose_rows
        print(f"{'pose: pycolmap unknown f (peer: PnP known f)':{w}}{p_u * 1e3:>8.1f}ms"
              f"{p_o * 1e3:>8.1f}ms{p_u / p_o:>7.1f}x")
        print(f"{'pose: pycolmap known f (peer: PnP known f)':{w}}{p_k * 1e3:>8.1f}ms"
              f"{p_o * 1e3:>8.1f}ms{p_k / p_o:>7.1f}x")


if __name__ == "__main__":
    main()
