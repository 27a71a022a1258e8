"""Generate the bundled sample bag ``bags/demo`` (deterministic, bit for bit).

Three camera streams — an ``indoor`` room (the shipped head's domain), an ``outdoor`` street
(zero-shot), and the same outdoor street through the ``classical-silent`` backbone (which, like
feed-forward backbones, never flags a frame lost: failures it does not announce) — each cut into
overlapping tuples of S = 5 frames (stride 2). Per tuple the bag holds, at one log time:

* ``/geocond/image_batch``      ``msg_defs/ImageBatch`` (rgb8 images + camera_info),
* ``/geocond/backbone_output``  ``msg_defs/BackboneOutput``, precomputed by the stream's backbone
  (``classical`` or ``classical-silent``) so the demo does not recompute it,
* ``/geocond/ground_truth``     ``msg_defs/FramePoses`` (the rendered camera-from-world poses).

Frame ids are stream-wide (indoor 0.., outdoor 1000.., silent outdoor 2000..). MCAP chunks are
zstd-compressed.

    python bags/generate.py [--out bags/demo] [--frames 15] [--force]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

# family, trajectory, seed, frame id offset, backbone (registry name)
STREAMS = (("indoor", "mixed", 11, 0, "classical"), ("outdoor", "mixed", 23, 1000, "classical"),
           ("outdoor", "mixed", 23, 2000, "classical-silent"))
TUPLE_SIZE = 5
STRIDE = 2
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 500_000_000
TOPICS = {
    "/geocond/image_batch": "msg_defs/msg/ImageBatch",
    "/geocond/backbone_output": "msg_defs/msg/BackboneOutput",
    "/geocond/ground_truth": "msg_defs/msg/FramePoses",
}


def batches(frames: int):
    """Yield ``(batch_id, family, frame_ids, images, K, gt_cam_from_world, prediction, seconds)``."""
    from geocond_core.backbones import make_backbone
    from geocond_core.data.synth import render_scene

    batch_id = 0
    for family, trajectory, seed, offset, name in STREAMS:
        backbone = make_backbone(name)
        seq = render_scene(family, frames, trajectory, seed)
        for start in range(0, frames - TUPLE_SIZE + 1, STRIDE):
            idx = np.arange(start, start + TUPLE_SIZE)
            ids = (offset + idx).astype(np.int64)
            t0 = time.perf_counter()
            pred = backbone(list(seq.images[idx]), seq.K[idx], ids)
            yield batch_id, family, ids, seq.images[idx], seq.K[idx], seq.cam_from_world[idx], pred, \
                time.perf_counter() - t0
            batch_id += 1


def generate(out: Path, frames: int = 15) -> int:
    from geocond_ros.bag import BagWriter
    from geocond_ros.conversions import (make_header, make_image_batch, matrices_to_poses,
                                         prediction_to_backbone_output)
    from geocond_ros.typestore import canonical_cdr
    from msg_defs.msg import FramePoses

    n = 0
    with BagWriter(out, compress=True) as bag:
        for topic, msgtype in TOPICS.items():
            bag.add_topic(topic, msgtype)
        for batch_id, family, ids, images, K, gt, pred, _seconds in batches(frames):
            t = START_NS + batch_id * PERIOD_NS
            ib = make_image_batch(batch_id, ids, images, K, t, frame_id=f"{family}_camera")
            # inference_time is fixed (not the measured wall time) so the bag is bit-for-bit reproducible
            bo = prediction_to_backbone_output(pred, batch_id, make_header(t, f"{family}_world"), 0.0)
            gtm = FramePoses(header=make_header(t, f"{family}_world"), batch_id=batch_id,
                             frame_ids=[int(i) for i in ids], cam_from_world=matrices_to_poses(gt))
            for k, (topic, msg) in enumerate((("/geocond/image_batch", ib), ("/geocond/backbone_output", bo),
                                              ("/geocond/ground_truth", gtm))):
                bag.write(topic, t + k, canonical_cdr(msg, TOPICS[topic]))
            n += 1
            print(f"batch {batch_id}: {family} frames {ids.tolist()}, lost {int(pred.lost.sum())}", flush=True)
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "demo")
    ap.add_argument("--frames", type=int, default=15, help="frames rendered per stream")
    ap.add_argument("--force", action="store_true", help="replace an existing bag")
    args = ap.parse_args(argv)
    if args.out.exists():
        if not args.force:
            print(f"{args.out} exists (use --force to regenerate)", file=sys.stderr)
            return 1
        shutil.rmtree(args.out)
    n = generate(args.out, args.frames)
    size = sum(p.stat().st_size for p in args.out.iterdir())
    print(f"wrote {n} batches to {args.out} ({size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
