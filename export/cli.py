"""nerf-export: checkpoint.pt -> model.onnx, optionally checked against torch.

    nerf-export runs/lego/checkpoint.pt                 # writes runs/lego/model.onnx
    nerf-export checkpoint.pt -o viewer/lego.onnx --check
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from export.files import cli_entry

EXIT_PARITY = 1


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerf-export",
        description="Export a nerf-onnx checkpoint to a self-contained ONNX file (weights "
                    "embedded, viewer metadata in metadata_props).",
        epilog="Exit codes: 0 ok, 1 --check parity above tolerance, 2 bad input.",
    )
    parser.add_argument("checkpoint", type=Path, help="checkpoint.pt written by nerf-train")
    parser.add_argument("-o", "--output", type=Path, default=None,
                        help="ONNX file to write (default: model.onnx next to the checkpoint)")
    parser.add_argument("--opset", type=_positive_int, default=None,
                        help="ONNX opset (default: the exporter's, 20 with torch 2.13; "
                             "18 and newer work, older ones only where onnx's version "
                             "converter succeeds; an opset that is not reached is an error)")
    parser.add_argument("--check", action="store_true",
                        help="run onnx.checker, then compare onnxruntime with torch on random "
                             "and real inputs (atol = rtol = 1e-5)")
    parser.add_argument("--chunk", type=_positive_int, default=65536,
                        help="rows per onnxruntime call in --check (default: 65536)")
    parser.add_argument("--provider", default="cpu",
                        help="onnxruntime provider for --check: cpu (default), cuda, ... "
                             "(falls back to cpu with a warning if unavailable)")
    return parser


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # torch is imported here, not at module level: `nerf-export --help` stays instant
    from export import onnx_export
    from train.checkpoint import build_model, load_checkpoint

    output = args.output or args.checkpoint.parent / "model.onnx"
    payload = load_checkpoint(args.checkpoint)
    model = build_model(payload, args.checkpoint)
    start = time.perf_counter()
    onnx_export.export_model(
        model, payload["kind"], payload.get("render_config") or {}, payload.get("metrics") or {},
        output, args.opset, iteration=payload.get("iteration"), source=str(args.checkpoint),
    )
    seconds = time.perf_counter() - start
    from export.runtime import read_metadata

    metadata = read_metadata(output)
    size_mb = output.stat().st_size / 1e6
    print(f"wrote {output} ({size_mb:.1f} MB, kind {metadata['kind']}, opset "
          f"{metadata['opset']}) in {seconds:.1f} s")
    if not args.check:
        return 0
    return _check(model, output, args.chunk, args.provider)


def _check(model, output: Path, chunk: int, provider: str) -> int:
    from export import onnx_export, runtime

    try:
        onnx_export.check_model_file(output)
    except Exception as error:  # onnx's ValidationError / InferenceError
        print(f"onnx.checker: FAILED ({str(error).splitlines()[0][:160]})")
        return EXIT_PARITY
    print("onnx.checker: ok")
    onnx_model = runtime.open_model(output, provider=provider)
    rows = onnx_export.check_parity(model, onnx_model, chunk=chunk)
    print(f"parity vs torch (chunk {chunk}, {onnx_model.providers[0]}, "
          f"atol {onnx_export.PARITY_ATOL:g}, rtol {onnx_export.PARITY_RTOL:g}):")
    print("| inputs | n | output | max abs diff | within tolerance | torch repeat diff |")
    print("| --- | ---: | --- | ---: | --- | ---: |")
    for row in rows:
        print(f"| {row.inputs} | {row.n} | {row.output} | {row.max_abs_diff:.2e} | "
              f"{'yes' if row.ok else 'NO'} | {row.torch_repeat_diff:.1e} |")
    unstable = max(row.torch_repeat_diff for row in rows)
    if unstable > onnx_export.PARITY_ATOL:
        print(f"note: torch's own output changed by {unstable:.1e} between two identical calls: "
              "the reference is unstable on this machine, not necessarily the export")
    if all(row.ok for row in rows):
        print("parity: ok")
        return 0
    print("parity: FAILED")
    return EXIT_PARITY

