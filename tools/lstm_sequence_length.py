"""Open-loop mirror error of ConvLSTM runs against the number of frames they run over from the
zero state: what decides how a ConvLSTM may be run in the loop (``control.learned.LSTMController``,
``memory``).

    python tools/lstm_sequence_length.py RUN [RUN ...] [--runs training/medium] [--lengths 5 10 20 30 48]

The paper's recipe trains a ConvLSTM on sequences of 20 frames from the zero state with one
prediction scored, after the last. Run over another number of frames, the network is outside
what it learned; this measures by how much, on the medium campaign's validation split (the
windows cut to each length, the target two frames after the last input; persistence beside),
by R-magnitude bin, in nm RMS on the mirror. A length near the campaign's 50-frame windows
leaves fewer samples. One torch thread, beside running trainings.
"""

from __future__ import annotations

import argparse
import sys

import torch

from runs_evaluate import mirror_error, run_folders, run_networks  # the sibling tool (tools/ is on sys.path when run)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run names (folders under --runs holding best.pt)")
    ap.add_argument("--runs", dest="folder", default="training/medium", help="where the runs are")
    ap.add_argument("--lengths", type=int, nargs="+", default=[5, 10, 20, 30, 48],
                    help="sequence lengths, frames (1 to 48: the campaign's windows are 50 frames, the target 2 after)")
    ap.add_argument("--n-samples", type=int, default=600, help="validation samples a length")
    args = ap.parse_args(argv)
    bad = [n for n in args.lengths if not 1 <= n <= 48]
    if bad:
        ap.error(f"--lengths {bad}: each must be in 1..48 frames")
    runs = run_folders(ap, args.folder, args.runs)
    torch.set_num_threads(1)
    nets, scales, kinds = run_networks(runs)
    for r, kind in kinds.items():
        if kind != "lstm":
            ap.error(f"run {r!r} holds a {kind!r} network, not a ConvLSTM")
    preds = {"persistence": "persistence", **nets}
    for n in args.lengths:
        ol = mirror_error(preds, scales, args.n_samples, history=n)
        print(f"\n{n} frames from the zero state: mirror error, nm RMS, by R-magnitude bin")
        print(ol.wfe_rms_nm.to_pandas().round(1).to_string(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
