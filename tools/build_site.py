"""Build the companion site (``make docs``): stage the repository's pages where they link to one
another, add a page of the headline preset's figures with their captions, and run MkDocs
(``mkdocs.yml``; notebooks through mkdocs-jupyter, rendered as committed, not executed).

Staged into ``build/site-src/``: every file git tracks (or would: new files not ignored) but
the training checkpoints, so that the
README's and the docs' relative links (to ``docs/usage.md``, ``results/medium/claims.md``,
``weights/medium/MODEL_CARD.md``, a source file ...) resolve in the site as in the repository.
The site is written to ``build/site/``; ``tests/site/test_site.py`` opens it in Chromium.

    python tools/build_site.py [--preset medium]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "build" / "site-src"
SITE = ROOT / "build" / "site"
# not staged: training state (GBs over the history, no page links into it)
SKIP = ("training/",)
CAPTION = re.compile(r"plots\.show\(\s*fig\s*,\s*figures\s*/\s*f\"\{NAME\}(?P<suffix>[^\"]*)\.png\"\s*,\s*(?P<caption>(?:\"(?:[^\"\\]|\\.)*\"\s*)+)\)",
                     re.S)


def tracked() -> list[str]:
    # tracked files and new ones not ignored: a site built before a commit shows the work tree
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT, capture_output=True, check=True).stdout
    return [p for p in out.decode().split("\0") if p and not p.startswith(SKIP)]


def stage() -> None:
    if SRC.exists():
        shutil.rmtree(SRC)
    for rel in tracked():
        src = ROOT / rel
        if src.is_file():
            dst = SRC / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)


def _notebook_text(path: Path) -> tuple[str, str]:
    """(title, code) of a notebook: its first heading and its code cells joined."""
    nb = json.loads(path.read_text())
    title, code = path.stem, []
    for cell in nb["cells"]:
        src = "".join(cell["source"])
        if cell["cell_type"] == "markdown" and title == path.stem:
            m = re.search(r"^#\s+(.+)$", src, re.M)
            if m:
                title = m.group(1).strip()
        elif cell["cell_type"] == "code":
            code.append(src)
    return title, "\n".join(code)


def figures_page(preset: str) -> Path:
    """``figures.md``: every figure of ``figures/<preset>/`` with its notebook's title and
    caption (from ``notebooks/``) and a link to the executed notebook."""
    lines = [f"# Figures of the {preset} preset", "",
             f"Every figure as `aoc reproduce --preset {preset}` wrote it, with the caption its notebook gives it "
             f"and a link to the executed notebook (its numbers, checks and the code that made it).", ""]
    for png in sorted((ROOT / "figures" / preset).glob("*.png")):
        number = png.stem.split("_", 1)[0]
        nbs = sorted((ROOT / "results" / preset / "notebooks").glob(f"{number}_*.ipynb"))
        sources = sorted((ROOT / "notebooks").glob(f"{number}_*.ipynb"))
        title, caption = png.stem, ""
        if nbs:
            # title and caption from the notebook's source, which may be newer than its executed run
            title, code = _notebook_text(sources[0] if sources else nbs[0])
            suffix = png.stem[len(nbs[0].stem):]
            for m in CAPTION.finditer(code):
                if m.group("suffix") == suffix:
                    caption = "".join(json.loads(s) for s in re.findall(r"\"(?:[^\"\\]|\\.)*\"", m.group("caption")))
            mag = re.fullmatch(r"_mag(\d+(?:\.\d+)?)", suffix)
            if not caption and mag:  # a per-magnitude panel the notebook saves beside its figure
                caption = f"The figure above, at magnitude {mag.group(1)}."
        lines += [f"## {title}" + (f" ({suffix.strip('_').replace('_', ' ')})" if nbs and suffix else ""), "",
                  f"![{png.stem}](figures/{preset}/{png.name})", ""]
        if caption:
            lines += [caption, ""]
        if nbs:
            lines += [f"Notebook: [{nbs[0].stem}](results/{preset}/notebooks/{nbs[0].name}).", ""]
    out = SRC / "figures.md"
    out.write_text("\n".join(lines))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="medium", help="whose figures the figures page shows (default: medium)")
    args = p.parse_args(argv)
    stage()
    figures_page(args.preset)
    cmd = [sys.executable, "-m", "mkdocs", "build", "--clean", "--config-file", str(ROOT / "mkdocs.yml")]
    return subprocess.run(cmd, cwd=ROOT).returncode


if __name__ == "__main__":
    sys.exit(main())
