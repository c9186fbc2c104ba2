"""``aoc models`` (list and verify the shipped weights) and ``aoc ship NAME SOURCE`` (add to
them); see :mod:`aocompanion.zoo.shipped`.

``aoc`` registers this module under both names; ``add_arguments`` tells them apart by the
parser's program name ("aoc models" / "aoc ship") and ``run`` by ``args.command``.
"""

from __future__ import annotations

import argparse
import json
import sys

from aocompanion.cli.types import add_preset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    if parser.prog.split()[-1] == "ship":
        parser.add_argument("name", help="PRESET/MODEL, e.g. quick/dense (MODEL: its directory under data/PRESET/models)")
        parser.add_argument("source", help="training directory or checkpoint, linear predictor (.pt) or gain scan (.nc)")
        parser.add_argument("--campaign", default=None, metavar="STORE",
                            help="the campaign store it was trained on (recorded in the manifest)")
        parser.add_argument("--commit", default=None, metavar="SHA",
                            help="git commit of the code that trained it (default: the checkpoint's, else HEAD)")
        return
    add_preset(parser, None, "only this preset's weights (default: every preset's)")
    parser.add_argument("--json", action="store_true", help="one JSON object: the manifest path and its entries")
    parser.add_argument("--cards", action="store_true",
                        help="write the model cards (weights/PRESET/MODEL_CARD.md) of every preset that ships "
                             "networks, or of --preset, from the manifest and the committed results")
    parser.add_argument("--verify", action="store_true",
                        help="check the manifest, every entry and file (sha256, size), files no entry names and "
                             "the complete sets; exit 2 naming each problem")


def _size(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def _table(entries: list[dict]) -> str:
    def cell(v, fmt="{}"):
        return "-" if v is None else fmt.format(v)

    def epochs(e):  # best epoch / epochs trained (a fine-tune's best epoch is in fine_tune)
        ft = e.get("fine_tune")
        if ft is not None and ft.get("best_epoch") is not None:
            return f"{ft['best_epoch']}/{e['epochs_trained']}"
        if e.get("epochs_trained") is None:
            return cell(e.get("epochs"))
        return f"{cell(e.get('epochs'))}/{e['epochs_trained']}"

    def val(e):  # the validation score the network was selected on, with its unit
        ft = e.get("fine_tune")
        if ft is not None:
            return cell(ft.get("best_val_strehl_k"), "K Strehl {:.4f}")
        t = e.get("training") or {}
        if t.get("select_on") == "val_mirror_nm":
            return cell(t.get("best_val_mirror_nm"), "{:.1f} nm mirror")
        return cell(e.get("best_val_l1"), "L1 {:.4g}")

    def seen(e):  # training samples seen and passes over the training split
        t = e.get("training") or {}
        if t.get("samples_seen") is None:
            return "-"
        return f"{t['samples_seen']:,}" + (f" ({t['passes']:.1f})" if t.get("passes") is not None else "")

    def ended(e):  # how training ended; a budget that ended it before convergence says so
        stopped, t = e.get("stopped_by"), e.get("training") or {}
        if t.get("converged") is False and stopped not in (None, "not converged"):
            return f"{stopped}, not converged"
        return cell(stopped)

    rows = [("name", "type", "kind", "parameters", "best/epochs", "samples (passes)", "best validation", "size",
             "ended")]
    def size(e):  # a malformed entry's size is the audit's to report, not the table's to crash on
        b = e.get("bytes")
        return _size(b) if isinstance(b, int) and not isinstance(b, bool) else "?"

    rows += [(str(e.get("name")), str(e.get("type")), cell(e.get("kind")), cell(e.get("parameters"), "{:,}"),
              epochs(e), seen(e), val(e), size(e), ended(e)) for e in entries]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    right = {3, 4, 5, 6, 7}  # numbers
    return "\n".join("  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
                     .rstrip() for r in rows)


def _cards(preset: str | None) -> int:
    from aocompanion.paper.model_cards import write_cards
    from aocompanion.zoo.shipped import list_models

    presets = [preset] if preset else sorted({e["name"].split("/")[0] for e in list_models() if e["type"] == "network"})
    if not presets:
        raise ValueError("no preset ships a network (see aoc models); nothing to write cards for")
    for p in presets:
        print(f"wrote {write_cards(p)}")
    return 0


def _curve(e: dict) -> dict[str, list] | None:
    """A network's training curve, column -> values by evaluation (the shipped metrics.csv: per
    epoch, or per evaluation for runs counted in samples), numbers as numbers and None where
    nothing was measured (JSON has no NaN); None when the file cannot be read (``--verify``
    names it)."""
    import csv
    import math

    from aocompanion.train.run import read_metrics_csv
    from aocompanion.zoo.shipped import weights_dir

    try:
        rows = read_metrics_csv(weights_dir() / e["metrics_file"])
    except (OSError, csv.Error, UnicodeDecodeError):
        return None

    def measured(v):
        return None if isinstance(v, float) and not math.isfinite(v) else v

    return {k: [measured(r.get(k)) for r in rows] for k in (rows[0] if rows else {})}


def _models(args: argparse.Namespace) -> int:
    from aocompanion.zoo.shipped import ShippedWeightsError, audit, list_models, manifest_path

    if args.cards:
        return _cards(args.preset)
    report = audit(args.preset) if args.verify else None
    try:
        entries = [e for e in list_models(args.preset) if isinstance(e, dict)]
    except ShippedWeightsError:  # an unreadable manifest: the audit names it
        if report is None:
            raise
        entries = []
    if report is not None:
        ok = set(report["verified"])
        for e in entries:
            e["verified"] = e.get("name") in ok
    if args.json:
        for e in entries:
            if e.get("metrics_file"):
                e["curve"] = _curve(e)
        doc = {"manifest": str(manifest_path()), "models": entries}
        if report is not None:
            doc["verify"] = {k: report[k] for k in ("entries", "files", "problems")}
        print(json.dumps(doc, sort_keys=True, default=str))
    elif not entries:
        where = manifest_path() if manifest_path().is_file() else f"{manifest_path()} (no manifest there)"
        print(f"no shipped weights{f' for preset {args.preset}' if args.preset else ''} in {where}")
    else:
        print(_table(entries))
    if report is None:
        return 0
    if not args.json:
        print(f"checked {report['entries']} entries and {report['files']} files of {report['manifest']} "
              f"(sha256 and size), the files in {manifest_path().parent} and the complete sets: "
              + ("all verified" if not report["problems"] else f"{len(report['problems'])} problems"))
    for message in report["problems"]:
        print(f"aoc models: {message}", file=sys.stderr)
    return 2 if report["problems"] else 0


def _ship(args: argparse.Namespace) -> int:
    from aocompanion.zoo.shipped import manifest_path, ship, weights_dir

    e = ship(args.name, args.source, campaign_store=args.campaign, code_commit=args.commit)
    print(f"shipped {e['name']} ({e['type']}{', ' + e['kind'] if e.get('kind') else ''}) -> "
          f"{weights_dir() / e['file']} ({_size(e['bytes'])}, sha256 {e['sha256'][:12]}); "
          f"manifest {manifest_path()}")
    return 0


def run(args: argparse.Namespace) -> int:
    return _ship(args) if args.command == "ship" else _models(args)
