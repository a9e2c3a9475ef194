"""End-to-end ``Detector.detect`` latency on a real KITTI sweep (front 90°), fp32 and int8 onnxruntime side
by side with torch eager (same weights), and the network's achieved GFLOP/s.

The model is the paper-size LaserNet (channels 64/64/128, 2 + 2 residual blocks) with RANDOM weights
(seed 0) unless ``--model PATH`` names an exported ``.onnx``: the trained model comes later. A randomly
initialised head predicts background everywhere, so post-processing finds no foreground and its time is
the threshold pass alone (``bench_postprocess.py`` measures post-processing under load). The int8
model is quantized here (static QDQ, uint8 activations, int8 per-channel weights) on ``--calibration``
simulated sim-val frames; with ``--model`` it is made from that file, and ``--int8-model PATH`` times that
int8 file instead (the shipped one, quantized on its own calibration frames).

GFLOP/s = 2 × MACs / network time, MACs counted by ``bench_network.count_macs`` (Conv2d and
ConvTranspose2d hooks) on the torch model — for ``--model``, rebuilt from the file's network config;
compared with this CPU's fp32 matrix-multiply rate, measured in the same run (:func:`matmul_gflops`:
torch's 2048 × 2048 fp32 ``mm`` on ``--threads`` threads: a yardstick, not a ceiling, since onnxruntime's
fused convolutions have come out at 105 % of it in a ``--quick`` run). The int8
model's figure counts the same MACs (an "effective" rate).

Threads: ``--threads`` (default 2, this machine's CPUs) for onnxruntime's intra-op pool and torch
(OMP_NUM_THREADS / MKL_NUM_THREADS are set to it and OPENBLAS_NUM_THREADS to 1 before numpy and torch
load); torch is also timed on one thread.
Every timing is the median of ``--repeats`` runs after a warm-up, all in one process.

Usage: ``python benchmarks/bench_detect.py [--sweep FILE.bin] [--model MODEL.onnx] [--int8-model M.onnx]
[--repeats 9] [--quick]``
(``--quick``: the half-width network (32/32/64), 3 repeats, 2 calibration frames — a smoke run).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name, median_ms

DEFAULT_SWEEP = (
    Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "training" / "velodyne" / "000000.bin"
)


def matmul_gflops(torch, n: int = 2048, repeats: int = 7) -> float:
    """fp32 GFLOP/s of torch's ``n × n`` matrix multiply on its current threads (median of ``repeats``).

    Measured, not taken from notes: these VMs change CPU model between sessions (Xeon with AMX, EPYC).
    """
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    ms = median_ms(lambda: torch.mm(a, b), repeats, warmup=2)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def _detect_breakdowns(
    detectors: dict[str, object], sweep_path: Path, repeats: int
) -> dict[str, dict[str, float]]:
    """Per detector, the median of each timing field over ``repeats`` ``detect_file`` calls (after one
    warm-up each), the detectors taking turns call by call (who goes first alternates), so that a phase
    of the noisy VM slows them alike and their ratio holds."""
    names = list(detectors)
    for name in names:
        detectors[name].detect_file(sweep_path)
    runs: dict[str, list] = {name: [] for name in names}
    for k in range(repeats):
        for name in names if k % 2 == 0 else names[::-1]:
            runs[name].append(detectors[name].detect_file(sweep_path).timings)
    fields = ("decode", "range_image", "network", "postprocess", "total")
    return {
        name: {f: statistics.median(getattr(t, f) for t in timings) for f in fields}
        for name, timings in runs.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a KITTI .bin sweep")
    parser.add_argument(
        "--model", type=Path, default=None, help="benchmark this .onnx instead of random weights"
    )
    parser.add_argument("--repeats", type=count, default=9)
    parser.add_argument("--threads", type=count, default=2)
    parser.add_argument("--calibration", type=count, default=8, help="sim-val frames to calibrate int8 on")
    parser.add_argument(
        "--int8-model",
        type=Path,
        default=None,
        help="time this int8 .onnx (e.g. the shipped models/lasernet.onnx) instead of quantizing --model",
    )
    parser.add_argument("--quick", action="store_true", help="half-width network, 3 repeats, 2 frames")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.calibration = 3, 2
    # before anything is timed: the int8 model's FileNotFoundError came after ~19 s of timing
    for flag, model in (("--model", args.model), ("--int8-model", args.int8_model)):
        if model is not None and not model.is_file():
            parser.error(f"{flag} {model} is not a file")
    if not args.sweep.is_file():
        print(f"no sweep at {args.sweep}: pass --sweep FILE.bin", file=sys.stderr)
        return 2

    # Before numpy and torch load: torch's OpenMP pool at --threads; OpenBLAS (numpy) at one thread, so
    # that its pool does not compete for the cores (the runtime's numpy work is element-wise).
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    os.environ["MKL_NUM_THREADS"] = str(args.threads)
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import onnx
    import onnxruntime as ort
    import torch
    from bench_network import count_macs

    from model_export.export import export_onnx
    from model_export.network import LaserNet, LaserNetConfig
    from model_export.quantize import calibration_images, int8_node_counts, quantize_int8
    from service.detector import Detector, DetectorSettings
    from service.model_metadata import ModelMetadata
    from service.range_image import build_range_image
    from service.sweep import read_sweep

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path = Path(tmp) / "fp32.onnx"
        if args.model is None:
            torch.manual_seed(0)
            config = LaserNetConfig(channels=(32, 32, 64)) if args.quick else LaserNetConfig()
            model = LaserNet(config).eval()
            export_onnx(model, fp32_path, model_version="random-weights")
            size = "half-width" if args.quick else "paper-size"
            what = f"{size} config {config.channels}, random weights (seed 0)"
        else:
            fp32_path.write_bytes(args.model.read_bytes())
        # The file's metadata without a session: no onnxruntime thread pool before torch is timed.
        graph = onnx.load(str(fp32_path), load_external_data=False)
        metadata = ModelMetadata.from_props({p.key: p.value for p in graph.metadata_props})
        if args.model is not None:
            config = LaserNetConfig.from_dict(dict(metadata.network))
            model = LaserNet(config).eval()  # for the MAC count and the torch timing only (random weights)
            what = (
                f"{args.model} ({metadata.model_name} {metadata.model_version}); "
                "torch row: the same config with random weights"
            )
        image = build_range_image(read_sweep(args.sweep), metadata.sensor, metadata.image).image[None]
        macs = count_macs(model, torch.from_numpy(image))

        def torch_forward() -> None:
            with torch.inference_mode():
                model(torch.from_numpy(image))

        matmul = matmul_gflops(torch)
        torch_ms = median_ms(torch_forward, args.repeats, warmup=1)
        # Also one thread: when another process takes a core, torch's OpenMP pool stalls at every
        # barrier (measured here: 0.1 s → 2.5 s for the half-width network); one thread is immune.
        torch.set_num_threads(1)
        torch_one_ms = median_ms(torch_forward, args.repeats, warmup=1)
        torch.set_num_threads(args.threads)
        settings = DetectorSettings(intra_op_threads=args.threads)
        fp32 = Detector(fp32_path, settings=settings)
        meta = fp32.metadata
        if args.int8_model is None:
            int8_path = Path(tmp) / "int8.onnx"
            start = time.perf_counter()
            quantize_int8(fp32_path, int8_path, calibration_images("sim-val", meta, frames=args.calibration))
            made = f"quantized in {time.perf_counter() - start:.1f} s on {args.calibration} sim-val frames"
        else:
            int8_path = args.int8_model
            made = f"{int8_path} as given"
        int8 = Detector(int8_path, settings=settings)
        counts = int8_node_counts(int8_path)
        breakdowns = _detect_breakdowns(
            {"onnxruntime fp32": fp32, "onnxruntime int8": int8}, args.sweep, args.repeats
        )

    print(f"# LaserNet end-to-end detect — {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC")
    print()
    print(
        f"{cpu_name()} ({platform.machine()}), onnxruntime {ort.__version__}, torch {torch.__version__}, "
        f"{args.threads} threads (of {len(os.sched_getaffinity(0))} allowed CPUs), median of {args.repeats} "
        "(fp32 and int8 taking turns call by call; the torch rows before them)"
    )
    print()
    print(f"- model: {what}")
    print(f"- sweep: {args.sweep} (front 90°, image 5 × {meta.height} × {meta.width})")
    print(
        f"- MACs per image: {macs / 1e9:.2f} G; fp32 matmul (torch mm 2048², measured) {matmul:.0f} GFLOP/s"
    )
    print(f"- int8: {made}; optimized graph: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    print()
    print(
        "| runtime | decode [ms] | range image [ms] | network [ms] | postprocess [ms] | total [ms] "
        "| GFLOP/s | of matmul |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, b in breakdowns.items():
        gflops = 2 * macs / 1e6 / b["network"]
        print(
            f"| {name} | {b['decode']:.1f} | {b['range_image']:.1f} | {b['network']:.1f} | "
            f"{b['postprocess']:.1f} | {b['total']:.1f} | {gflops:.0f} | {gflops / matmul:.0%} |"
        )
    for name, ms in (
        (f"torch eager fp32, {args.threads} threads", torch_ms),
        ("torch eager fp32, 1 thread", torch_one_ms),
    ):
        gflops = 2 * macs / 1e6 / ms
        print(f"| {name} (network only) | | | {ms:.1f} | | | {gflops:.0f} | {gflops / matmul:.0%} |")
    ratio = breakdowns["onnxruntime fp32"]["network"] / breakdowns["onnxruntime int8"]["network"]
    print()
    print(f"int8 network speed-up over fp32: {ratio:.2f}×")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
