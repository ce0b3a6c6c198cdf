"""The import layering of docs/design.md: rlaif.critic sits below rlaif.reward, and rlaif never imports the recipes."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_critic_backend_imports_nothing_of_rlaif_reward():
    code = ("import sys, rlaif.critic, rlaif.critic.backend; "
            "print(sorted(m for m in sys.modules if m.startswith('rlaif.reward')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]"


def test_the_label_types_live_below_both_and_rlaif_reward_reexports_them():
    from rlaif.critic import backend
    from rlaif.data import labels
    from rlaif.reward import ABSTAIN, Label
    from rlaif.reward.labeller import ABSTAIN as labeller_abstain, Label as labeller_label

    assert Label is labels.Label is labeller_label is backend.Label
    assert all(x != x for x in (ABSTAIN, labeller_abstain, backend.ABSTAIN))  # NaN
    assert Label(ABSTAIN).abstained and not Label(0.5, "Answer: 0").abstained


def test_rlaif_never_imports_the_recipes():
    offenders = []
    for path in sorted((ROOT / "rlaif").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} imports {n}" for n in names
                          if n.split(".")[0] in ("recipes", "rlaif_recipes")]
    assert not offenders, offenders
