"""MobileNetV3-Small's depthwise convolutions: oneDNN's convolution against the dense per-channel matrix, layer by layer.

For every depthwise layer the encoder meets at ``--sizes`` px (its input map,
kernel and stride, found by running the encoder), at each batch of
``--batches`` (1 with the channels of the grouped network's 4 encoders: the
online adapter's pass; 32: a training batch; 64: a prediction batch), on one
torch thread:

- ``conv``: ``F.conv2d`` (groups = channels), forward and backward;
- ``dense``: each channel's dense matrix (``opere_rl.modules.encoders.dense_depthwise``), forward and backward;
- ``forward_conv`` / ``forward_dense``: the forward pass alone, under ``no_grad`` (predictions);
- the paths :func:`~opere_rl.modules.encoders.depthwise_conv2d` takes there
  with a backward pass (``path``) and forward alone (``forward_path``), by
  ``dense_depthwise_pays`` (1 × 1 maps at stride 1 take the one-tap product
  and are left out), and the ratios conv / dense.

Medians over ``--repeats`` calls after a warm-up; the layer sums of the chosen
paths against the convolution everywhere are the saving per pass. Prints and
writes JSON (``--out``) with the machine description.

    python benchmarks/bench_depthwise.py [--sizes 32 64] [--batches 1 32 64] [--repeats 20] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from machine import describe_machine, write_json

from opere_rl.modules.encoders import (
    DepthwiseConv2d,
    MobileNetV3SmallEncoder,
    dense_depthwise,
    dense_depthwise_pays,
    reachable_taps,
)

#: Encoders run as one grouped network by the online adapter (2 members × camera and map).
GROUPED_ENCODERS = 4


def layer_shapes(size: int) -> list[tuple[int, int, int, int]]:
    """(channels, map side, kernel, stride) of each depthwise layer of MobileNetV3-Small on ``size`` px images."""
    encoder, shapes = MobileNetV3SmallEncoder().eval(), []
    for module in encoder.modules():
        if isinstance(module, DepthwiseConv2d):
            module.register_forward_hook(
                lambda m, inputs, _: shapes.append((inputs[0].shape[1], inputs[0].shape[-1], m.kernel_size[0], m.stride[0])))
    with torch.no_grad():
        encoder(torch.rand(1, 3, size, size))
    return shapes


def median_ms(fn: Callable[[], Any], repeats: int) -> float:
    fn()
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def measure(channels: int, side: int, kernel: int, stride: int, batch: int, repeats: int) -> dict[str, Any]:
    x = torch.randn(batch, channels, side, side, requires_grad=True)
    weight = torch.randn(channels, 1, kernel, kernel, requires_grad=True)
    pad = kernel // 2
    grad = torch.randn_like(F.conv2d(x, weight, None, stride, pad, 1, channels))

    def conv() -> torch.Tensor:
        return F.conv2d(x, weight, None, stride, pad, 1, channels)

    def matrix() -> torch.Tensor:
        return dense_depthwise(x, weight, None, (stride, stride), (pad, pad))

    row = {
        "channels": channels, "side": side, "kernel": kernel, "stride": stride, "batch": batch,
        "path": "dense" if dense_depthwise_pays(batch, side, side, (kernel, kernel), backward=True) else "conv",
        "forward_path": "dense" if dense_depthwise_pays(batch, side, side, (kernel, kernel), backward=False) else "conv",
        "conv_ms": median_ms(lambda: conv().backward(grad), repeats),
        "dense_ms": median_ms(lambda: matrix().backward(grad), repeats),
    }
    with torch.no_grad():
        row["forward_conv_ms"] = median_ms(conv, repeats)
        row["forward_dense_ms"] = median_ms(matrix, repeats)
    row["ratio"] = row["conv_ms"] / row["dense_ms"]
    row["forward_ratio"] = row["forward_conv_ms"] / row["forward_dense_ms"]
    return row


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64], help="image sizes in px (default 32 64)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32, 64], help="batches (default 1 32 64; 1 runs grouped)")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per measurement (default 20)")
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for size in args.sizes:
        for channels, side, kernel, stride in layer_shapes(size):
            first, last = reachable_taps(side, kernel, 1, kernel // 2)
            if stride == 1 and first == last:
                continue  # the one-tap product
            for batch in args.batches:
                grouped = GROUPED_ENCODERS if batch == 1 else 1
                row = {"px": size, **measure(channels * grouped, side, kernel, stride, batch, args.repeats)}
                rows.append(row)
                print(f"{size:3d} px  batch {batch:2d}  C {row['channels']:4d}  {side:2d}x{side:<2d} k{kernel} s{stride}: "
                      f"conv {row['conv_ms']:6.3f} ms  dense {row['dense_ms']:6.3f} ms  ({row['ratio']:5.2f} x; "
                      f"forward {row['forward_ratio']:5.2f} x)  -> {row['path']}, forward alone {row['forward_path']}")
    totals = {}
    for size in args.sizes:
        for batch in args.batches:
            cell = [r for r in rows if r["px"] == size and r["batch"] == batch]
            total = {
                "conv_ms": sum(r["conv_ms"] for r in cell),
                "chosen_ms": sum(r[f"{r['path']}_ms"] for r in cell),
                "forward_conv_ms": sum(r["forward_conv_ms"] for r in cell),
                "forward_chosen_ms": sum(r[f"forward_{r['forward_path']}_ms"] for r in cell),
            }
            total["ratio"] = total["conv_ms"] / total["chosen_ms"]
            total["forward_ratio"] = total["forward_conv_ms"] / total["forward_chosen_ms"]
            totals[f"{size}px_batch{batch}"] = total
            print(f"{size} px, batch {batch}: forward and backward {total['conv_ms']:.2f} ms by convolution, "
                  f"{total['chosen_ms']:.2f} ms by the chosen paths ({total['ratio']:.2f} x); forward alone "
                  f"{total['forward_conv_ms']:.2f} ms, {total['forward_chosen_ms']:.2f} ms ({total['forward_ratio']:.2f} x)")
    result = {"machine": describe_machine(), "repeats": args.repeats, "layers": rows, "totals": totals}
    write_json(result, args.out)
    return result


if __name__ == "__main__":
    main()
