"""The docs name real options, link to real files, and the CI recipe is a well-formed workflow."""

import re
from collections import Counter
from pathlib import Path

import pytest

from pytest_policysafety.options import OPTIONS as TABLE

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
OPTIONS = {option.flag: option.ini for option in TABLE}
MENTION = re.compile(r"(?<![\w-])--(?:policy|safety|refine)[\w-]*")


def test_every_option_and_its_ini_key_is_in_the_options_page():
    rows = [
        line for line in (ROOT / "docs" / "options.md").read_text().splitlines() if line.startswith("| `--")
    ]
    documented = {re.match(r"\| `(--[\w-]+)", row).group(1): row for row in rows}
    assert set(documented) == set(OPTIONS)
    for flag, ini in OPTIONS.items():
        assert f"`{ini}`" in documented[flag], flag


@pytest.mark.parametrize("page", DOCS, ids=lambda p: p.name)
def test_the_docs_mention_only_real_options_and_link_to_real_files(page):
    text = page.read_text()
    assert set(MENTION.findall(text)) <= set(OPTIONS)
    for target in re.findall(r"\]\(([^)#]+\.md)\)", text):
        assert (page.parent / target).is_file(), target


def _anchors(page: Path) -> set[str]:
    """The anchors GitHub gives ``page``'s headings: lower case, punctuation dropped but ``-``
    and ``_``, spaces as ``-``, a repeated one suffixed ``-1``, ``-2``, ...; code blocks skipped."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    anchors, seen = set(), Counter()
    for heading in re.findall(r"^#+\s+(.*)$", text, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        anchors.add(f"{slug}-{seen[slug]}" if seen[slug] else slug)
        seen[slug] += 1
    return anchors


@pytest.mark.parametrize("page", DOCS, ids=lambda p: p.name)
def test_every_link_to_a_section_names_a_heading_of_its_page(page):
    for target, anchor in re.findall(r"\]\(([^)#\s]*)#([^)\s]+)\)", page.read_text()):
        linked = page.parent / target if target else page
        assert anchor in _anchors(linked), f"{target or page.name}#{anchor}"


def test_the_ci_recipe_is_a_workflow_that_gates_uploads_and_refines():
    yaml = pytest.importorskip("yaml")
    text = (ROOT / "docs" / "ci.md").read_text()
    workflow = yaml.safe_load(re.search(r"```yaml\n(.*?)\n```", text, re.S).group(1))
    gate, refine = workflow["jobs"]["gate"], workflow["jobs"]["refine"]
    runs = {step.get("name"): step.get("run", "") for step in gate["steps"]}
    assert any(run.startswith("bash .github/policy-gate.sh") for run in runs.values())
    script = (ROOT / "docs" / "ci" / "policy-gate.sh").read_text()  # run by tests/test_ci_recipe.py
    assert '--policy="$policy"' in script and "--safety-artifacts=safety-artifacts" in script
    assert "git add .policysafety" in script
    uploads = next(s for s in gate["steps"] if s.get("uses", "").startswith("actions/upload-artifact"))
    assert uploads["if"] == "always()"
    assert {"safety-report.json", "safety-artifacts/", ".policysafety/"} <= set(
        uploads["with"]["path"].split()
    )
    # upload-artifact 4.4+ leaves out hidden files (.policysafety/) unless told, and must not hide that
    assert uploads["with"]["include-hidden-files"] is True
    assert "if-no-files-found" not in uploads["with"]
    # the plugin is on no package index: it is installed from its repository or a wheel
    plugin = workflow["env"]["PLUGIN"]
    assert "git+" in plugin or plugin.endswith(".whl[plots]")
    refine_run = next(s["run"] for s in refine["steps"] if s.get("run", "").startswith("pytest"))
    assert "--refine" in refine_run and "-n" not in refine_run.split()
    from pytest_policysafety.options import default_output

    refined = next(s for s in refine["steps"] if s.get("uses", "").startswith("actions/upload-artifact"))
    assert str(default_output("candidate.zip")) in refined["with"]["path"].split()


def test_the_readme_s_first_run_installs_only_the_package_and_its_test_command_is_the_ci_s():
    blocks = re.findall(r"```bash\n(.*?)\n```", (ROOT / "README.md").read_text(), re.S)
    main = next(b for b in blocks if "--policy=example_project/policies/cartpole.zip" in b)
    assert ".venv/bin/pip install torch==2.13.0 -e . &&" in main and "[dev]" not in main
    test = next(b for b in blocks if b.endswith(".venv/bin/python -m pytest -q"))
    ci = (ROOT / ".ci" / "run").read_text()
    install = re.search(r"\.venv/bin/pip install (?:-q )?(.*)", ci).group(1)
    assert f".venv/bin/pip install {install} && .venv/bin/python -m pytest -q" in test
    assert install == "torch==2.13.0 -e '.[dev]'"
