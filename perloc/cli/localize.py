"""`perloc localize` and `perloc fit-confidence`."""

from __future__ import annotations

import argparse
from dataclasses import replace

from perloc.cli.common import (
    UsageError,
    add_localize_options,
    add_matches_options,
    correspondences_of,
    localizer_of,
)


def add_localize(sub) -> None:
    p = sub.add_parser("localize", help="where photos were taken, their heading, and how sure")
    p.add_argument("model", help="a model folder from 'perloc train'")
    p.add_argument("photos", nargs="+", metavar="PHOTO")
    p.add_argument("--precision", type=float, default=0.95,
                   help="answers below the probability threshold of this precision are "
                        "'unknown' (default 0.95)")
    p.add_argument("--json", action="store_true", help="the full evidence as JSON")
    p.add_argument("--near", metavar="LAT,LNG,RADIUS_M|exif",
                   help="a position prior (e.g. the phone's GPS fix and its accuracy): only "
                        "database views within it are shortlisted, and an answer outside it "
                        "is 'unknown'; 'exif': each photo's own EXIF GPS fix, within 3x the "
                        "accuracy it states (at least 20 m; 50 m when it states none)")
    add_matches_options(p)
    add_localize_options(p)
    p.set_defaults(func=_cmd_localize)


def _cmd_localize(args: argparse.Namespace) -> int:
    import json

    from perloc.localize.batch import localize_photos, read_photo, settings_unlike_map

    for photo in args.photos:  # every photo readable before the model is loaded
        read_photo(photo)
    from perloc.geo.prior import Prior

    correspondences = correspondences_of(args, args.photos)
    near = None
    if args.near == "exif":  # each photo its own fix; one without keeps no prior
        near = [Prior.from_exif(photo) for photo in args.photos]
    elif args.near:
        near = Prior.parse(args.near)
    loc = localizer_of(args).with_correspondences(correspondences)
    if correspondences is not None and loc.confidence is not None and \
            loc.confidence.fitted_on.get("matches") != correspondences.to_json():
        import sys

        print("perloc: note: the confidence map was fitted on other matches (perloc's own, "
              "unless it says otherwise): its threshold's precision is not promised for these; "
              "fit it with the same --matches", file=sys.stderr)
    unlike = settings_unlike_map(loc)
    if unlike:
        import sys

        print(f"perloc: note: the confidence map was fitted with other settings "
              f"({', '.join(unlike)}): its threshold's precision is not promised for these; "
              "fit it with the same ones", file=sys.stderr)
    answers = localize_photos(loc, args.photos, n_workers=args.workers,
                              progress=len(args.photos) > 1 and not args.json, near=near)
    if args.json:
        print(json.dumps([a.to_json() for a in answers], indent=1))
    else:
        for a in answers:
            print(a.line())
    return 0


def add_fit_confidence(sub) -> None:
    p = sub.add_parser("fit-confidence",
                       help="fit the localization probability on tuning photos: cut from the "
                            "dataset's own panoramas, or given as a CSV",
                       epilog="examples:\n  perloc fit-confidence demo_output/dataset/models/"
                              "fv128\n  perloc fit-confidence MODEL tuning.csv --workers 2",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="a model folder from 'perloc train'")
    p.add_argument("queries", nargs="?",
                   help="tuning photos of known position: CSV with file, lat, lng (default: "
                        "photos cut from the model's dataset, each localized without its own "
                        "panorama's views)")
    p.add_argument("--photos", type=int,
                   help="how many tuning photos to cut when no CSV is given (default 300: "
                        "perloc.localize.self_tuning.SelfTuningConfig's)")
    p.add_argument("--seed", type=int, default=0, help="their random seed (default 0)")
    p.add_argument("--priors", type=float, metavar="SHARE",
                   help="the share of tuning photos localized once more with a GPS prior drawn "
                        "around their position, so that the map knows what 'perloc localize "
                        "--near' changes (default 0.5 for photos cut from the dataset, 0 "
                        "with a CSV)")
    add_matches_options(p, "the tuning photos (with a CSV)")
    add_localize_options(p)
    p.set_defaults(func=_cmd_fit_confidence)


def _cmd_fit_confidence(args: argparse.Namespace) -> int:
    from perloc.localize.batch import fit_confidence
    from perloc.localize.confidence import CONFIDENCE_FILE
    from perloc.localize.self_tuning import GPS_ERROR

    loc = localizer_of(args, confidence=False)  # the stored map is what this replaces
    if args.matches and args.queries is None:
        raise UsageError("--matches needs the tuning photos as a CSV: the photos cut from the "
                         "dataset are not in hloc's files")
    if args.matches:
        from perloc.localize.batch import read_query_table

        photos = [r["path"] for r in read_query_table(args.queries)]
        loc = loc.with_correspondences(correspondences_of(args, photos))
    share = args.priors if args.priors is not None else (
        GPS_ERROR.share if args.queries is None else 0.0)
    if not 0 <= share <= 1:
        raise UsageError(f"--priors {share:g}: must be a share in [0, 1]")
    priors = replace(GPS_ERROR, share=share) if share > 0 else None
    if args.queries is None:
        from perloc.localize.batch import fit_self_confidence
        from perloc.localize.self_tuning import SelfTuningConfig

        tuning = SelfTuningConfig(seed=args.seed)
        if args.photos is not None:
            tuning = replace(tuning, photos=args.photos)
        m = fit_self_confidence(loc, tuning, n_workers=args.workers, progress=True,
                                priors=priors)
        what = "tuning photos cut from the dataset's own panoramas"
    else:
        m = fit_confidence(loc, args.queries, n_workers=args.workers, progress=True,
                           priors=priors)
        what = "queries"
    t = m.threshold(0.95)
    print(f"confidence map fitted on {m.fitted_on['count']} {what} "
          f"({m.fitted_on['right']} answered within {m.fitted_on['correct_radius']:g} m); "
          f"threshold for precision 0.95: {t:.3f} -> {loc.model.folder / CONFIDENCE_FILE}")
    return 0
