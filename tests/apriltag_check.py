"""An independent check of hilare track's synthetic frames: the AprilTag 3 detector's own
Python binding (pupil-apriltags, built from the upstream C sources) must find every tag that
`hilare bench track --save DIR` rendered, with its id, at the pixel where it was rendered.
Frames blurred beyond 1 px are the benchmark's hard settings, where tags are expected to be
lost: there a tag the reference misses is reported, not failed, but one it finds must still
be where it was rendered."""
import json
import math
import os
import re
import sys

import numpy as np
from PIL import Image
from pupil_apriltags import Detector


def main(folder: str, detector: Detector) -> int:
    truth = json.load(open(f"{folder}/truth.json"))
    failures = 0
    checked = 0
    for frame in truth:
        img = np.asarray(Image.open(f"{folder}/{frame['file']}").convert("L"))
        found = {d.tag_id: d for d in detector.detect(img)}
        blur = re.search(r"blur([0-9.]+)", frame["file"])
        hard = blur is not None and float(blur.group(1).rstrip(".")) > 1.0
        worst = 0.0
        for tag in frame["tags"]:
            d = found.get(tag["id"])
            if d is None:
                print(f"{frame['file']}: tag {tag['id']} not found (found {sorted(found)})")
                if not hard:
                    failures += 1
                continue
            e = math.hypot(d.center[0] - tag["u"], d.center[1] - tag["v"])
            worst = max(worst, e)
            checked += 1
            # The detector's centre is that of the distorted quad; the rendered one is the
            # true centre's projection: lens distortion over a tag moves them apart by < 1 px.
            if e > 1.0:
                print(f"{frame['file']}: tag {tag['id']} at {d.center}, rendered at ({tag['u']:.2f}, {tag['v']:.2f}): {e:.2f} px off")
                failures += 1
        print(f"{frame['file']}: {len(frame['tags'])} tags rendered, {len(found)} found, worst centre {worst:.2f} px")
    print(f"{checked} passed, {failures} failed", flush=True)
    return 1 if failures or not checked else 0


if __name__ == "__main__":
    # pupil-apriltags' Detector.__del__ frees its tag families before the detector that still
    # points at them, which crashes now and then (a segmentation fault after every check had
    # run, in CI): the detector is held here, never freed, and the process leaves without the
    # interpreter's teardown.
    DETECTOR = Detector(families="tag36h11", quad_decimate=1.0, refine_edges=1)
    code = main(sys.argv[1], DETECTOR)
    sys.stdout.flush()
    os._exit(code)
