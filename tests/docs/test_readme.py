"""The README is a short guide for users: at most 150 lines, and nothing in it that only makes
sense inside this project's history or on one machine."""

from __future__ import annotations

import re

from tests.helpers import REPO

README = (REPO / "README.md").read_text()


def test_the_readme_fits_in_150_lines():
    assert len(README.splitlines()) <= 150


def test_the_readme_names_no_issue_commit_or_machine_path():
    assert not re.search(r"\bissues? #?\d+", README, re.I)
    assert not re.search(r"\b[0-9a-f]{12,40}\b", README)  # a commit hash
    assert not re.search(r"(?<![\w.])/(?:tmp|work|home|root|Users)/", README)  # an absolute path of a machine


def test_the_changelog_and_the_licence_are_there():
    assert (REPO / "CHANGELOG.md").is_file() and (REPO / "LICENSE").is_file() and (REPO / "CITATION.cff").is_file()


def test_no_committed_output_names_a_machine_path():
    # results, weights and executed notebooks are read on other machines: a path of the one
    # that made them (a scratch copy, a temporary directory) means nothing there
    import subprocess

    found = subprocess.run(["git", "-C", str(REPO), "grep", "-l", "-a", "-E", r"/(tmp|work|home/[a-z]+)/", "--",
                            "results", "weights", "figures"], capture_output=True, text=True).stdout.split()
    assert found == []


def test_no_committed_output_names_an_issue():
    # an issue number means something only inside this project's tracker, not to a reader of
    # the results, the weights' cards or the executed notebooks
    import subprocess

    found = subprocess.run(["git", "-C", str(REPO), "grep", "-n", "-a", "-i", "-E", r"\bissues? #?[0-9]+", "--",
                            "results", "weights", "figures"], capture_output=True, text=True).stdout.splitlines()
    assert found == []
