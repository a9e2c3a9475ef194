"""The LaserNet network on this CPU: parameters, MACs per image, forward time in three execution modes.

MACs are counted by forward hooks on every Conv2d (output elements × in-channels/groups × kernel area)
and ConvTranspose2d (input elements × out-channels × kernel area); BN, ReLU, additions and the decoding
are not counted (well under 1 % of the total). Forward times are medians of ``--repeats`` runs of one
``model(image)`` in eval mode under ``torch.inference_mode`` with ``--threads`` threads (default 2,
this machine's cores), all three modes in one run, taking turns run by run (after 2 warm-up runs each):

- fp32 eager (NCHW);
- fp32 channels_last (model and input in NHWC memory format);
- bf16 autocast + channels_last (oneDNN uses AMX on Sapphire Rapids).

Usage: ``python benchmarks/bench_network.py [--repeats 11] [--width 512] [--batch 1] [--quick]``
(``--quick``: a 64 × 64 image, 3 repeats, for a smoke run).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _harness import count, cpu_name, medians_taking_turns


def count_macs(model, image) -> int:  # torch is imported lazily, hence no annotations
    """Multiply-accumulates of one forward pass of ``model(image)``, per image of the batch."""
    import torch
    from torch import nn

    total = 0

    def hook(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, nn.ConvTranspose2d):
            x = inputs[0]
            total += (
                (x.numel() // x.shape[0])
                * module.out_channels
                * module.kernel_size[0]
                * module.kernel_size[1]
            )
        elif isinstance(module, nn.Conv2d):
            per_output = (module.in_channels // module.groups) * module.kernel_size[0] * module.kernel_size[1]
            total += (output.numel() // output.shape[0]) * per_output

    handles = [
        m.register_forward_hook(hook)
        for m in model.modules()
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))
    ]
    try:
        with torch.inference_mode():
            model(image)
    finally:
        for handle in handles:
            handle.remove()
    return total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=count, default=11)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--batch", type=count, default=1)
    parser.add_argument("--threads", type=count, default=2)
    parser.add_argument("--quick", action="store_true", help="64 × 64 image, 3 repeats")
    args = parser.parse_args(argv)
    if args.quick:
        args.width, args.repeats = 64, 3

    import torch

    from model_export.network import LaserNet, LaserNetConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = LaserNetConfig()
    model = LaserNet(config).eval()
    # A plausible image: every cell filled with a point 5–60 m away; timings do not depend on values.
    shape = (args.batch, 5, args.height, args.width)
    image = torch.rand(shape) * torch.tensor([55.0, 2.0, 1.5, 1.0, 0.0]).view(1, 5, 1, 1)
    image += torch.tensor([5.0, -1.5, -0.75, 0.0, 1.0]).view(1, 5, 1, 1)
    params = sum(p.numel() for p in model.parameters())
    macs = count_macs(model, image[:1])

    def run(m: torch.nn.Module, x: torch.Tensor, bf16: bool) -> None:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            m(x)

    last_model = LaserNet(config).eval()
    last_model.load_state_dict(model.state_dict())
    last_model = last_model.to(memory_format=torch.channels_last)
    last_image = image.contiguous(memory_format=torch.channels_last)
    modes = [
        ("fp32 eager", lambda: run(model, image, False)),
        ("fp32 channels_last", lambda: run(last_model, last_image, False)),
        ("bf16 autocast + channels_last", lambda: run(last_model, last_image, True)),
    ]
    # the modes taking turns run by run: one after the other, their ratios compared three moments of a
    # noisy VM
    medians = medians_taking_turns([fn for _, fn in modes], args.repeats, warmup=2)
    times = [(name, ms) for (name, _), ms in zip(modes, medians, strict=True)]

    print(f"# LaserNet network forward — {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC")
    print()
    print(
        f"{cpu_name()} ({platform.machine()}), torch {torch.__version__}, {args.threads} threads "
        f"(of {os.cpu_count()} CPUs), image {args.batch} × 5 × {args.height} × {args.width}, "
        f"median of {args.repeats}"
    )
    print()
    print(f"- parameters: {params:,}")
    print(
        f"- MACs per 5 × {args.height} × {args.width} image: {macs / 1e9:.2f} G "
        "(hook count: Conv2d + ConvTranspose2d)"
    )
    print(
        f"- config: channels {config.channels}, residual blocks per extraction / aggregation module "
        f"{config.extraction_blocks} / {config.aggregation_blocks}"
    )
    print()
    print("| mode | forward [ms] | per image [ms] | vs fp32 eager | GMAC/s |")
    print("|---|---:|---:|---:|---:|")
    base = times[0][1]
    for name, ms in times:
        per_image = ms / args.batch
        print(f"| {name} | {ms:.1f} | {per_image:.1f} | {base / ms:.2f}× | {macs / 1e6 / per_image:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
