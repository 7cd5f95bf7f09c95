"""Marker extraction time per 640x576 frame (Azure Kinect NFOV unbinned), on simulated frames of
the walking subject (the markers one sensor sees, plus ghosts) and on a dense synthetic frame
(every marker of a large set visible at once).

    python benchmarks/sensors_extract.py [--repeats 300] [--dense 90]

Prints median / p95 / min milliseconds per frame and the load average while it ran (the target
is <= 2 ms per frame on the 2-core development machine).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from noisetail_addon.core.sensors.camera import Intrinsics, RigidTransform  # noqa: E402
from noisetail_addon.core.sensors.extract import ExtractOptions, MarkerExtractor  # noqa: E402
from noisetail_addon.core.sensors.simulate import Emitter, SensorRenderer, SimConfig, SimSensor, Simulator  # noqa: E402


def dense_frame(count: int, seed: int = 0):
    """One sensor 2.5 m in front of a 1.6 x 1.8 m wall of ``count`` markers."""
    rng = np.random.default_rng(seed)
    config = SimConfig(ghost_rate=0.0)
    sensor = SimSensor("dense", Intrinsics.azure(), RigidTransform.look_at([0, 1.0, 2.5], [0, 1.0, 0]))
    renderer = SensorRenderer(sensor, config, rng)
    world = np.stack([rng.uniform(-0.8, 0.8, count), rng.uniform(0.1, 1.9, count), rng.uniform(-0.2, 0.2, count)], 1)
    cam = renderer.camera_from_world.apply(world)
    dist = np.linalg.norm(cam, axis=1)
    emitters = Emitter(cam, np.full(count, config.marker_radius), config.marker_gain / dist ** 2,
                       dist - config.marker_radius)
    return renderer.render(emitters, None)


def time_frames(extractor, frames, repeats):
    for ir, depth in frames[:3]:
        extractor(ir, depth)
    out = []
    for i in range(repeats):
        ir, depth = frames[i % len(frames)]
        start = time.perf_counter()
        extractor(ir, depth)
        out.append(time.perf_counter() - start)
    return 1000 * np.asarray(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--dense", type=int, default=90, help="markers in the dense frame")
    args = parser.parse_args(argv)
    sim = Simulator(SimConfig(seconds=0.5), seed=0)
    frames, counts = [], []
    extractor = MarkerExtractor(Intrinsics.azure(), ExtractOptions())
    for ir, depth, _ in sim.take():
        for k in range(len(sim.rig)):
            frames.append((ir[k], depth[k]))
            counts.append(len(extractor(ir[k], depth[k])))
    dense = [dense_frame(args.dense)]
    load_before = os.getloadavg()
    walk = time_frames(extractor, frames, args.repeats)
    crowd = time_frames(extractor, dense, args.repeats)
    load_after = os.getloadavg()
    print(f"load average {load_before[0]:.2f} -> {load_after[0]:.2f} ({os.cpu_count()} CPUs)")
    print(f"walk frames (640x576, {np.mean(counts):.1f} markers each): median {np.median(walk):.2f} ms, "
          f"p95 {np.percentile(walk, 95):.2f} ms, min {walk.min():.2f} ms")
    print(f"dense frame (640x576, {len(extractor(*dense[0]))} markers): median {np.median(crowd):.2f} ms, "
          f"p95 {np.percentile(crowd, 95):.2f} ms, min {crowd.min():.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
