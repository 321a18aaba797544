"""Reading a video's keyframes from an object store: a whole download to a local file, or PyAV on a seekable fsspec file.

    python benchmarks/video_read.py [--seconds 60] [--actions 30] [--width 1920 --height 1080] [--gop 60] [--repeat 3]

Encodes an H.264 video (barcoded frames, see benchmarks/extract.py), uploads it to a local S3 endpoint (moto's
server, started here, on a loopback port) and times, for the keyframes of --actions actions:

  local     the video already on local disk: the floor
  download  `video_on_disk` (what ingest does for a URL root): one sequential GET into a temporary file, then the
            same decode on the local file
  seekable  PyAV reading an `fsspec` file opened on the object (readahead block cache): every seek past the cached
            block is a ranged GET

All three decode with the same loop (from each needed keyframe to the last target after it, each group once) and
check every frame's barcode. Runs are paired: each repeat runs the three back to back; ratios are taken per repeat and
their min and median printed, with the bytes each read from the store and its GET count. A loopback endpoint answers
in about a millisecond; a real bucket's first byte takes tens of milliseconds, so the seekable path's many ranged
GETs cost more there than here, while the download's single GET does not.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import av

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.extract import FPS, floor_decode, floor_plan, make_actions, read_barcode, write_video  # noqa: E402
from mpi_data.frames.extract import video_on_disk  # noqa: E402
from tests.s3 import apply_env, start_s3  # noqa: E402


def decode_keyframes(source, keyframes: list[int]) -> int:
    """Demux `source` (a path or a binary file), then decode the groups holding `keyframes`; frames read right."""
    with av.open(source) as c:
        plan = floor_plan(c, keyframes)
        codes, _ = floor_decode(c, plan, read_barcode)
    return sum(codes.get(plan.pts_of[n]) == n for n in keyframes)


class _Counting:
    """A binary file that counts the bytes read through it and the reads that were not sequential."""

    def __init__(self, f):
        self.f, self.bytes, self.jumps, self._at = f, 0, 0, 0

    def read(self, n=-1):
        b = self.f.read(n)
        self.bytes += len(b)
        self._at += len(b)
        return b

    def seek(self, offset, whence=0):
        pos = self.f.seek(offset, whence)
        if pos != self._at:
            self.jumps += 1
        self._at = pos
        return pos

    def tell(self):
        return self.f.tell()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--actions", type=int, default=30)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--gop", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="video-read-"))
    video = work / "v.mp4"
    print(f"encoding {args.seconds} s of {args.width}x{args.height} H.264, GOP {args.gop} ...", flush=True)
    write_video(video, args.seconds, args.width, args.height, args.gop)
    keyframes = sorted({n for a in make_actions(args.seconds * FPS, args.actions) for n in a})
    server = start_s3()
    try:
        apply_env(server.env)
        import s3fs

        bucket = server.bucket()
        fs = s3fs.S3FileSystem(skip_instance_cache=True)
        fs.put_file(str(video), f"{bucket[5:]}/root/v.mp4")
        size = video.stat().st_size
        print(f"video {size / 1e6:.1f} MB, {len(keyframes)} keyframes of {args.actions} actions; endpoint "
              f"{server.endpoint}\n")
        times: dict[str, list[float]] = {"local": [], "download": [], "seekable": []}
        read_bytes = jumps = 0
        for _ in range(args.repeat):
            t = time.perf_counter()
            right = decode_keyframes(str(video), keyframes)
            times["local"].append(time.perf_counter() - t)
            assert right == len(keyframes), f"local: {right} of {len(keyframes)} frames right"

            t = time.perf_counter()
            with video_on_disk(f"{bucket}/root", "v.mp4") as path:
                right = decode_keyframes(str(path), keyframes)
            times["download"].append(time.perf_counter() - t)
            assert right == len(keyframes), f"download: {right} of {len(keyframes)} frames right"

            t = time.perf_counter()
            with fs.open(f"{bucket[5:]}/root/v.mp4", "rb") as f:
                counted = _Counting(f)
                right = decode_keyframes(counted, keyframes)
            times["seekable"].append(time.perf_counter() - t)
            assert right == len(keyframes), f"seekable: {right} of {len(keyframes)} frames right"
            read_bytes, jumps = counted.bytes, counted.jumps
    finally:
        server.stop()

    n = len(keyframes)
    print(f"{'method':<10} {'ms/keyframe (median)':>21} {'read from store':>16}")
    print(f"{'local':<10} {statistics.median(times['local']) / n * 1e3:>21.2f} {'-':>16}")
    print(f"{'download':<10} {statistics.median(times['download']) / n * 1e3:>21.2f} {size / 1e6:>13.1f} MB")
    print(f"{'seekable':<10} {statistics.median(times['seekable']) / n * 1e3:>21.2f} {read_bytes / 1e6:>13.1f} MB"
          f"  ({jumps} seeks through the file object)")
    for a, b in (("download", "local"), ("seekable", "local"), ("seekable", "download")):
        r = [x / y for x, y in zip(times[a], times[b], strict=True)]
        print(f"{a}/{b}: min {min(r):.2f}, median {statistics.median(r):.2f}")


if __name__ == "__main__":
    main()
