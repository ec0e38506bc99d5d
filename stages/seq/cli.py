"""``python -m stages.seq.synth``: write synthesised sequences as sequence directories.

    python -m stages.seq.synth OUT_DIR [--motion demo] [--frames 60] [--garment dress] ...
    python -m stages.seq.synth OUT_PARENT --demo          # both demo sequences
    python -m stages.seq.synth OUT_DIR --meshseq ../shared/data/meshseq/pdance.npz --frames 100

The body model comes from ``--model`` (SMPL-layout .npz/.pkl), ``--toy-model`` (tiny,
for trying things out) or, by default, the project's default model built from the
MakeHuman data (``stages.body.build_default``; about a minute).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from types import MappingProxyType

from stages.seq.synth import SynthParams, meta_for, synthesise
from stages.seq.writer import write_sequence

log = logging.getLogger(__name__)

DEMO = MappingProxyType({
    "demo_motion": SynthParams(motion="demo", n_frames=60, seed=0, subject="demo"),
    "demo_turntable": SynthParams(motion="turntable", n_frames=36, seed=1, subject="demo"),
})
"""The embedded demo: the generator parameters pipeline.yaml uses (docs/sequences.md)."""


def _model(args) -> dict | None:
    if args.meshseq is not None and not args.demo:
        return None
    if args.model:
        from stages.body.model import BodyModel

        return BodyModel.load(args.model).to_arrays()
    if args.toy_model:
        from stages.body.toy import make_toy_model

        return make_toy_model(n_around=16, n_rings=8)
    from stages.body.build_default import build_default_model

    log.info("building the default body model (about a minute)")
    return build_default_model()


def write_synthesised(directory: Path, params: SynthParams, model: dict | None, overwrite: bool = False) -> Path:
    """Synthesise one sequence and write it as a sequence directory (base name = sequence name)."""
    s = synthesise(params, model)
    meta = meta_for(params, directory.name, len(s.depth_mm))
    return write_sequence(directory, s.depth_mm, params.camera, fps=meta["fps"], subject=meta["subject"],
                          kind=meta["kind"], markers=s.markers, gt=s.gt, overwrite=overwrite)


def main(argv: list[str] | None = None) -> None:
    d = SynthParams()
    ap = argparse.ArgumentParser(prog="python -m stages.seq.synth", description="Write a synthesised depth sequence.")
    ap.add_argument("out", type=Path, help="sequence directory to write (with --demo: the folder for both)")
    ap.add_argument("--demo", action="store_true", help="write the two embedded demo sequences")
    ap.add_argument("--motion", default=d.motion, help="procedural motion name or 'bvh'")
    ap.add_argument("--frames", type=int, default=d.n_frames)
    ap.add_argument("--fps", type=float, default=d.fps)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--subject", default=d.subject)
    ap.add_argument("--kind", default=d.kind, choices=["", "motion", "turntable"])
    ap.add_argument("--garment", default=d.garment, choices=["none", "shirt_trousers", "dress"])
    ap.add_argument("--cloth-seed", type=int, default=d.cloth_seed)
    ap.add_argument("--distance", type=float, default=d.distance_m, help="metres from the camera")
    ap.add_argument("--yaw", type=float, default=d.yaw_deg, help="degrees about the vertical")
    ap.add_argument("--no-noise", action="store_true", help="render without Kinect v2 noise")
    ap.add_argument("--floor-bleed", type=int, default=d.floor_bleed_px, metavar="PX",
                    help="bleed the segmentation onto the floor around the feet, PX pixels wide")
    ap.add_argument("--bystander", type=float, default=d.bystander_m, metavar="M",
                    help="a second person standing M metres behind the subject (and --bystander-side to its "
                         "right), kept in the frames as a depth cut would keep them; 0: none")
    ap.add_argument("--bystander-side", type=float, default=d.bystander_side_m, metavar="M")
    ap.add_argument("--gt-edge", type=float, default=d.gt_edge_m, metavar="M",
                    help="body model: gt/ is the clothed surface remeshed at this edge length, metres "
                         "(0: the body model's own vertices)")
    ap.add_argument("--betas", type=float, nargs=10, help="body shape (10 values)")
    ap.add_argument("--meshseq", type=Path, help="meshseq npz to render instead of the body model")
    ap.add_argument("--meshseq-start", type=int, default=0)
    ap.add_argument("--meshseq-step", type=int, default=1)
    ap.add_argument("--bvh", type=Path, help="BVH file (with --motion bvh)")
    ap.add_argument("--bvh-start", type=int, default=0)
    ap.add_argument("--bvh-step", type=int, default=d.bvh_step)
    ap.add_argument("--bvh-keep-reference", action="store_true",
                    help="keep the BVH file's leading reference frames (T pose, blend); --bvh-start then counts from frame 0")
    ap.add_argument("--model", type=Path, help="SMPL-layout body model .npz/.pkl")
    ap.add_argument("--toy-model", action="store_true", help="use the tiny test model")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing sequence directory")
    args = ap.parse_args(argv)
    taken = [args.out / n for n in DEMO] if args.demo else [args.out]
    for t in taken:
        if t.exists() and not args.overwrite:
            ap.error(f"{t}: already exists (--overwrite replaces it)")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    model = _model(args)
    if args.demo:
        for name, params in DEMO.items():
            path = write_synthesised(args.out / name, params, model, args.overwrite)
            print(f"wrote {path} ({params.n_frames} frames)")
        return
    params = SynthParams(
        motion=args.motion, n_frames=args.frames, fps=args.fps, seed=args.seed, subject=args.subject,
        kind=args.kind, garment=args.garment, cloth_seed=args.cloth_seed, distance_m=args.distance,
        yaw_deg=args.yaw, noise=not args.no_noise, floor_bleed_px=args.floor_bleed, gt_edge_m=args.gt_edge,
        bystander_m=args.bystander, bystander_side_m=args.bystander_side,
        betas=tuple(args.betas or ()), meshseq=args.meshseq,
        meshseq_start=args.meshseq_start, meshseq_step=args.meshseq_step, bvh=args.bvh,
        bvh_start=args.bvh_start, bvh_step=args.bvh_step, bvh_skip_reference=not args.bvh_keep_reference)
    path = write_synthesised(args.out, params, model, args.overwrite)
    print(f"wrote {path} ({len(list((path / 'depth').iterdir()))} frames, {params.meshseq or params.motion})")


if __name__ == "__main__":
    main()
