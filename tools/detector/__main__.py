"""``python -m tools.detector train|export ...`` (see the package docstring)."""
from __future__ import annotations

import argparse

from . import compare, export, train


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m tools.detector", description=__import__("tools.detector").detector.__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    train.add_args(sub.add_parser("train", help="train LiteDet"))
    export.add_args(sub.add_parser("export", help="export a checkpoint to ONNX"))
    compare.add_args(sub.add_parser("compare", help="score several models side by side"))
    a = ap.parse_args(argv)
    {"train": train.cmd_train, "export": export.cmd_export, "compare": compare.cmd_compare}[a.cmd](a)


if __name__ == "__main__":
    main()
