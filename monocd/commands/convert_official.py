"""``monocd convert-official IN.pth OUT.pth``: the released MonoCD checkpoint -> ours.

The result loads into ``MonoCD(**ckpt['model_config'])`` (the ``released`` horizon profile, DCN neck,
head width 256), so the published weights run here; see :mod:`monocd.models.convert` for the mapping.
It also holds the resolved ``configs/monocd_released.yaml`` (or ``--config``), so ``monocd predict --ckpt``
and ``monocd eval`` take it like a checkpoint written by ``monocd train``.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "convert-official",
        help="convert the released MonoCD checkpoint into this package's format",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    parser.add_argument("input", help="released checkpoint (.pth; the weights under 'model')")
    parser.add_argument("output", help="where to write the converted checkpoint")
    parser.add_argument(
        "--config",
        default=None,
        help="config stored with the weights, for canvas, classes and decoding (default "
        "configs/monocd_released.yaml; the network fields always come from the weights)",
    )
    parser.add_argument(
        "--unsafe-load",
        action="store_true",
        help="unpickle arbitrary objects in the input (only for files you trust; needed when the "
        "checkpoint also stores non-tensor training state)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from monocd.engine.build import converted_config
    from monocd.engine.rundir import check_output
    from monocd.models.convert import convert_official_checkpoint

    check_output(args.output, flag="OUT", kind="file")
    ckpt = convert_official_checkpoint(args.input, args.output, unsafe_load=args.unsafe_load,
                                       config_for=lambda kwargs: converted_config(kwargs, args.config))
    n = sum(v.numel() for v in ckpt["model"].values() if v.is_floating_point())
    print(f"wrote {args.output}: {len(ckpt['model'])} tensors, {n / 1e6:.1f} M values, config {ckpt['model_config']}")
    return 0
