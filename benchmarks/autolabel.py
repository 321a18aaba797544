"""Auto-labelling throughput: batched local captioning, and request concurrency against a server.

    python benchmarks/autolabel.py [--samples 48] [--batch-sizes 1,8,16] [--threads 1]
                                   [--requests 96] [--latency-ms 100] [--concurrency 1,4,16]

(a) transformers backend: captions/s of the test-sized model (a tiny random LLaVA built from a config, two 224x224
    JPEG frames per prompt, 8 new tokens) on CPU, through `TransformersCaptioner` (the real pipeline path), per batch
    size; batch size 1 (one prompt per call) is the baseline the others are compared with.
(b) openai backend: requests/s and the peak number of requests in flight seen by a loopback chat-completions server
    that answers each request after a fixed latency, per `concurrency`; concurrency 1 (one request at a time) is the
    baseline, and concurrency / latency the ideal rate.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpi_data.autolabel.backend import CaptionRequest  # noqa: E402
from mpi_data.autolabel.server import ChatClient, OpenAICaptioner  # noqa: E402
from tests.autolabel.fake_server import FakeChatServer, say  # noqa: E402


def frames(n: int, size: int = 224) -> list[tuple[bytes, bytes]]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        pair = []
        for _ in range(2):
            img = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            pair.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes())
        out.append(tuple(pair))
    return out


PROMPT = ("The first image is a frame just before the interaction, the second image a frame just after it.\n"
          "The object the hand acts on is: cup.\nDescribe what the hand does to the object in a short phrase.")


def bench_local(samples: int, batch_sizes: list[int], threads: int) -> list[tuple]:
    import torch

    from mpi_data.autolabel.local import TransformersCaptioner
    from tests.autolabel.tiny_models import build_tiny_llava

    torch.set_num_threads(threads)
    reqs = [CaptionRequest(f"s{i}", PROMPT, a, b) for i, (a, b) in enumerate(frames(samples))]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        model = build_tiny_llava(Path(tmp) / "tiny-llava")
        for bs in batch_sizes:
            cap = TransformersCaptioner(str(model), device="cpu", dtype="float32", batch_size=bs, max_new_tokens=8)
            list(cap.stream(reqs[: min(bs, samples)]))  # warm-up: first-call allocations
            t0 = time.perf_counter()
            got = list(cap.stream(reqs))
            dt = time.perf_counter() - t0
            ok = sum(a.error is None for _, a in got)
            rows.append((bs, samples / dt, ok))
    return rows


def bench_server(requests: int, latency_s: float, levels: list[int]) -> list[tuple]:
    a, b = frames(1)[0]
    reqs = [CaptionRequest(f"s{i}", PROMPT, a, b) for i in range(requests)]
    rows = []
    for c in levels:
        with FakeChatServer(say("picks up the cup", delay_s=latency_s)) as srv:
            cap = OpenAICaptioner(ChatClient(srv.url, "served-model", timeout_s=30), concurrency=c)
            t0 = time.perf_counter()
            got = list(cap.stream(reqs))
            dt = time.perf_counter() - t0
            ok = sum(x.text == "picks up the cup" for _, x in got)
            rows.append((c, srv.peak, requests / dt, min(c, requests) / latency_s, ok))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--batch-sizes", default="1,8,16")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--requests", type=int, default=96)
    ap.add_argument("--latency-ms", type=float, default=100.0)
    ap.add_argument("--concurrency", default="1,4,16")
    args = ap.parse_args()

    local = bench_local(args.samples, [int(x) for x in args.batch_sizes.split(",")], args.threads)
    base = local[0][1]
    print(f"\n(a) transformers backend, tiny LLaVA, CPU, {args.threads} thread(s), {args.samples} samples")
    print(f"{'batch':>6} {'captions/s':>11} {'vs batch ' + str(local[0][0]):>12} {'answers':>8}")
    for bs, rate, ok in local:
        print(f"{bs:>6} {rate:>11.1f} {rate / base:>11.2f}x {ok:>8}")

    server = bench_server(args.requests, args.latency_ms / 1000, [int(x) for x in args.concurrency.split(",")])
    base = server[0][2]
    print(f"\n(b) openai backend, loopback server, {args.latency_ms:g} ms per request, {args.requests} requests")
    print(f"{'concurrency':>11} {'peak in flight':>15} {'requests/s':>11} {'ideal/s':>8} "
          f"{'vs c=' + str(server[0][0]):>8} {'answers':>8}")
    for c, peak, rate, ideal, ok in server:
        print(f"{c:>11} {peak:>15} {rate:>11.1f} {ideal:>8.1f} {rate / base:>7.2f}x {ok:>8}")


if __name__ == "__main__":
    main()
