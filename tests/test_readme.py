"""README.md's "Using DEPO in an existing RLlib pipeline": every snippet runs as written."""

import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _snippets():
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    section = text.split("## Using DEPO in an existing RLlib pipeline", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_the_section_has_its_snippets():
    assert len(_snippets()) >= 5


@pytest.mark.parametrize("index", range(len(_snippets())))
def test_readme_pipeline_snippet_runs(ray_session, index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # Tune's default storage stays in the test's folder
    code = _snippets()[index]
    code = code.replace("tune.RunConfig(stop=", f'tune.RunConfig(storage_path="{tmp_path}", stop=')
    code = code.replace("    verbose=0,\n)", f'    verbose=0,\n    storage_path="{tmp_path}",\n)')
    exec(compile(code, f"README.md snippet {index}", "exec"), {"__name__": "__readme__"})
