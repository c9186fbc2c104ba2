"""Which code made a file: the commit, and "+dirty" only when the code differs from it."""

from __future__ import annotations

import subprocess

from aocompanion.artefacts import paths, provenance


def _git(root, *args):
    subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True)


def test_dirty_means_the_code_differs_not_the_outputs(tmp_path, monkeypatch):
    (tmp_path / "aocompanion").mkdir()
    (tmp_path / "results").mkdir()
    (tmp_path / "aocompanion" / "m.py").write_text("x = 1\n")
    (tmp_path / "results" / "r.nc").write_text("old\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    monkeypatch.setattr(paths, "root", lambda: tmp_path)
    clean = provenance.git_head()
    assert clean is not None and provenance.COMMIT.fullmatch(clean)
    (tmp_path / "results" / "r.nc").write_text("a rerun rewrote it\n")
    assert provenance.git_head() == clean  # an output the run writes is not a code change
    (tmp_path / "aocompanion" / "m.py").write_text("x = 2\n")
    assert provenance.git_head() == clean + "+dirty"
    attrs = provenance.cf_attributes({"history": "earlier"}, "t", "written")
    assert attrs["history"].startswith("earlier\n") and attrs["history"].endswith(f"written with {attrs['source']}")
    assert attrs["source"] == f"aocompanion {provenance.VERSION} (commit {clean}+dirty)"
