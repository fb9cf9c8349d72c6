"""The README's quick start runs as written, and its commands name files that exist."""
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_quick_start_runs_and_trains():
    blocks = _python_blocks()
    assert blocks, "README has no python block"
    torch.manual_seed(0)
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)  # noqa: S102 - our own README
    assert namespace["td"]["action"].shape == (5, 2)
    assert torch.isfinite(namespace["loss"]).all()
    assert (namespace["td"]["action"].abs() <= 1).all()


def test_readme_commands_point_at_real_files():
    text = README.read_text()
    root = README.parent
    for path in re.findall(r"(examples/[\w/]+\.py|\.ci/\w+|benchmarks/[\w/]+\.py)", text):
        assert (root / path).exists(), f"README names {path}, which does not exist"


def test_readme_and_docs_links_resolve():
    """Every relative link of the README and of docs/*.md names a file in the repository."""
    root = README.parent
    pages = [README, *sorted((root / "docs").glob("*.md"))]
    missing = []
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+://|#|mailto:", target):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            if not path.exists():
                missing.append(f"{page.relative_to(root)} -> {target}")
    assert not missing, f"links to files that do not exist: {missing}"
