"""The tracked code and documents carry no development history: no work-session numbers, no absolute paths of the
machine they were written on. Facts stay, dated where the date matters (``git log --date=short``)."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WHERE = ("README.md", "docs", "rlaif", "recipes", "benchmarks", "scripts", "tests")
SUFFIXES = (".py", ".sh", ".md", ".json", ".csv", ".jsonl")
SESSION = re.compile(r"\bsessions? [0-9]|session-[0-9]", re.IGNORECASE)


def _tracked() -> list[Path]:
    proc = subprocess.run(["git", "ls-files", "-z", "--", *WHERE], cwd=ROOT, capture_output=True)
    if proc.returncode != 0:
        pytest.skip("not a git checkout: nothing tracked to check")
    names = [n for n in proc.stdout.decode().split("\0") if n.endswith(SUFFIXES)]
    return [ROOT / n for n in names if (ROOT / n).is_file()]  # a tracked file deleted in the work tree is skipped


def _hits(paths, found) -> list[str]:
    out = []
    for path in paths:
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if found(line):
                out.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:160]}")
    return out


def test_no_session_numbers():
    hits = _hits(_tracked(), SESSION.search)
    assert not hits, "development history (session numbers) in tracked files; say what was found, dated:\n" + \
        "\n".join(hits)


def test_no_paths_of_the_machine_the_checkout_lives_on():
    """The folder above the checkout (the parent of the repository's own folder), computed here, so the check holds
    wherever the repository is cloned; every document, script, source and recorded result is checked (results
    name the runs they read relative to the checkout, e.g. ``runs/pipeline/critic``)."""
    above = ROOT.parent
    if above == Path(above.anchor):
        pytest.skip("the checkout sits at the file-system root: no folder above it to look for")
    prefix = str(above) + "/"
    hits = _hits(_tracked(), lambda line: prefix in line)
    assert not hits, f"absolute paths under {prefix} in tracked files; use paths relative to the checkout:\n" + \
        "\n".join(hits)
