"""Where each training run under a folder stands: samples seen and passes, the learning rate,
the plateau rule's state (decays made, epochs since the last counted improvement, out of the
patience), how it ended, and its best validation score with the best epoch's mirror error by
magnitude bin; for a run going on, the hours left to its passes budget at its last epoch's
rate (the plateau rule may end it sooner). Read from each run's ``last.pt`` (open-loop trainer) or ``metrics.csv``
(closed-loop fine-tunes), so it costs a second and touches nothing.

    python tools/runs_status.py [RUNS]        RUNS: default training/medium
"""

from __future__ import annotations

import sys
from pathlib import Path

from aocompanion.models.weights import load_checkpoint
from aocompanion.train.run import read_metrics_csv
from aocompanion.train.trainer import checkpoint_schedule, epoch_score, mirror_bin_columns


def open_loop_line(name: str, ck: dict) -> str:
    tc = ck.get("train_config") or {}
    rows = ck.get("history_rows") or []
    select = ck.get("select_on", "val_l1")
    decays, since, _ = checkpoint_schedule(ck)
    n = (ck.get("data") or {}).get("n_samples")
    passes = f"{ck['samples_seen'] / n:.2f}" if n else "?"
    best = min(rows, key=lambda r: epoch_score(r, select)) if rows else {}  # as the trainer scores
    keys = mirror_bin_columns([best])
    bins = "/".join(f"{best[k]:.1f}" for k in keys) or "-"
    lr = rows[-1]["lr"] if rows else tc.get("lr")
    left = ""
    rate = float(rows[-1].get("samples_per_s") or 0) if rows else 0.0
    if not ck.get("ended_by") and n and tc.get("max_passes") and rate > 0:
        left = f"; <= {(tc['max_passes'] * n - ck['samples_seen']) / rate / 3600:.1f} h to {tc['max_passes']:g} passes"
    return (f"{name:28s} {ck['samples_seen']:>9d} {passes:>6s} {lr:>9.2g} {decays:>2d}/{tc.get('lr_decays', 0)} "
            f"{since:>2d}/{tc.get('patience')} {str(ck.get('ended_by') or 'going on'):>9s} "
            f"{ck.get('best_val', float('nan')):>8.2f} (epoch {best.get('epoch', '?')}) {bins}{left}")


def closed_loop_line(name: str, metrics: Path) -> str:
    rows = read_metrics_csv(metrics)
    if not rows:
        return f"{name:28s} no epoch yet"
    best = max(rows, key=lambda r: r["val_strehl_k"])
    return (f"{name:28s} closed loop: {int(rows[-1]['updates'])} updates, {len(rows) - 1} epochs, "
            f"validation K Strehl {rows[0]['val_strehl_k']:.4f} at the start, best {best['val_strehl_k']:.4f} "
            f"(epoch {int(best['epoch'])}), last {rows[-1]['val_strehl_k']:.4f}")


def main(runs: Path) -> int:
    print(f"{'run':28s} {'samples':>9s} {'passes':>6s} {'lr':>9s} decays since {'ended':>9s} "
          f"{'best':>8s}         best epoch's mirror error by bin, nm")
    for d in sorted(p for p in runs.iterdir() if (p / "last.pt").is_file()):
        ck = load_checkpoint(d / "last.pt")
        if "closed_loop" in ck:
            print(closed_loop_line(d.name, d / "metrics.csv"))
        else:
            print(open_loop_line(d.name, ck))
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1] if len(sys.argv) > 1 else "training/medium")))
