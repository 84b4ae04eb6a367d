"""Record an .oni file from OpenNI2's Dummy device with OpenNI2's own recorder (a test helper).

Run as a script in its own process (the Dummy driver has crashed processes on teardown):
``python tests/drivers/oni_recorder.py OUT.oni N_FRAMES [--lossy]`` records at least N_FRAMES
of each stream. Besides OUT.oni it writes
OUT.npz with the frames this process read from the device while recording, keyed by OpenNI2
frame index, so a test can compare playback with what the device produced.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np


def main(out: str, n_frames: int, lossy: bool) -> None:
    from openni import openni2
    from wheelchair_perception.drivers.openni2 import find_openni2_lib

    openni2.initialize(find_openni2_lib())
    dev = openni2.Device(b"Dummy")
    depth, color = dev.create_depth_stream(), dev.create_color_stream()
    depth.start()
    color.start()
    rec = openni2.Recorder(out.encode())
    rec.attach(depth, lossy)
    rec.attach(color, lossy)
    rec.start()
    seen: dict[str, np.ndarray] = {}
    n_depth = n_color = 0
    # Two frames more than asked: a frame read first may have arrived before rec.start().
    want = n_frames + 2
    deadline = time.monotonic() + 30
    while min(n_depth, n_color) < want and time.monotonic() < deadline:
        ready = openni2.wait_for_any_stream([depth, color], 2.0)
        if ready is None:
            continue
        f = ready.read_frame()
        h, w = f.height, f.width
        if ready is depth:
            n_depth += 1
            arr = np.frombuffer(f.get_buffer_as_uint16(), np.uint16).reshape(h, w)
            seen[f"depth_{f.frameIndex}_{f.timestamp}"] = arr.copy()
        else:
            n_color += 1
            rgb = np.frombuffer(f.get_buffer_as_uint8(), np.uint8).reshape(h, w, 3)
            seen[f"color_{f.frameIndex}_{f.timestamp}"] = rgb[:, :, ::-1].copy()
    # Stop and close the recorder while the device is still open: that finalizes the file.
    rec.stop()
    rec.close()
    np.savez(out.removesuffix(".oni") + ".npz", **seen)  # type: ignore[arg-type]  # numpy stub
    sys.stdout.flush()
    os._exit(0 if min(n_depth, n_color) >= want else 3)  # skip the Dummy driver's teardown


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), "--lossy" in sys.argv[3:])
