"""Container recipes: both Dockerfiles install through scripts/install.sh (the Makefile's recipe), the compose
file serves the viewer on loopback only, and install.sh really runs the pip commands the variables ask for.

No Docker engine runs here: install.sh is executed for real with ``VENV=system`` and a recording stand-in for the
Python interpreter (a shell script that logs its arguments), which checks the script's logic without installing.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILES = [ROOT / "docker" / "Dockerfile", ROOT / "docker" / "Dockerfile.cuda"]


def _env(dockerfile: Path) -> dict[str, str]:
    """ENV assignments of a Dockerfile (continuation lines joined)."""
    text = re.sub(r"\\\n\s*", " ", dockerfile.read_text())
    out: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("ENV "):
            for k, v in re.findall(r'(\w+)=("[^"]*"|\S+)', line[4:]):
                out[k] = v.strip('"')
    return out


def _makefile_torch_spec() -> str:
    m = re.search(r"^TORCH_SPEC \?= (.+)$", (ROOT / "Makefile").read_text(), re.M)
    assert m, "Makefile defines TORCH_SPEC"
    return m.group(1).strip()


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfiles_use_the_install_script(dockerfile):
    text = dockerfile.read_text()
    assert re.search(r"^RUN .*bash scripts/install\.sh", text, re.M)
    assert re.search(r"^COPY \. /app", text, re.M)
    assert "EXPOSE 8080" in text
    assert 'CMD ["opengs-fusion", "demo", "--host", "0.0.0.0", "--port", "8080"]' in text
    assert 'ENTRYPOINT ["sh", "/app/docker/entrypoint.sh"]' in text  # 0.0.0.0 needs a token: it prints one
    env = _env(dockerfile)
    assert env["VENV"] == "/opt/venv"
    # same torch pin as the Makefile, only the wheel index differs
    assert env["TORCH_SPEC"].split()[0] == _makefile_torch_spec()
    assert "libusb-1.0-0" in text and "libgomp1" in text


def test_cpu_and_cuda_variants():
    cpu, cuda = (_env(p) for p in DOCKERFILES)
    assert DOCKERFILES[0].read_text().startswith("#") and "FROM python:3.11-slim" in DOCKERFILES[0].read_text()
    assert re.search(r"^FROM nvidia/cuda:\S+-runtime", DOCKERFILES[1].read_text(), re.M)
    assert "whl/cpu" in cpu["TORCH_SPEC"] and re.search(r"whl/cu\d+", cuda["TORCH_SPEC"])
    assert cuda["EXTRAS"] == "cuda"
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r"^cuda = \[", pyproject, re.M), "the cuda extra exists"


def test_compose_binds_loopback_8080():
    text = (ROOT / "docker" / "compose.yaml").read_text()
    ports = re.findall(r'-\s*"([^"]+)"', text)
    assert ports and all(p == "127.0.0.1:8080:8080" for p in ports)
    assert "dockerfile: docker/Dockerfile" in text and "context: .." in text


def test_install_script_syntax_and_logic(tmp_path):
    bash = shutil.which("bash")
    assert bash
    script = ROOT / "scripts" / "install.sh"
    subprocess.run([bash, "-n", str(script)], check=True)
    log = tmp_path / "calls.log"
    fake = tmp_path / "python"
    fake.write_text(f'#!/bin/sh\necho "$@" >> "{log}"\n')
    fake.chmod(0o755)
    mk = (ROOT / "Makefile").read_text()
    assert re.search(r"VENV=\$\(VENV\) PYTHON=\$\(PYTHON\) TORCH_SPEC=\"\$\(TORCH_SPEC\)\" EXTRAS=test,ray bash "
                     r"scripts/install\.sh", mk)
    for spec, extras in ((_makefile_torch_spec(), "test,ray"), (_env(DOCKERFILES[1])["TORCH_SPEC"], "cuda")):
        log.unlink(missing_ok=True)
        env = {**os.environ, "VENV": "system", "PYTHON": str(fake), "TORCH_SPEC": spec, "EXTRAS": extras}
        subprocess.run([bash, str(script)], check=True, cwd=ROOT, env=env, capture_output=True)
        calls = log.read_text().splitlines()
        assert calls[0] == "-m pip install -q --upgrade pip"
        assert calls[1] == f"-m pip install -q {spec}"  # torch first, with the spec's own index
        assert calls[2] == f"-m pip install -q -e .[{extras}]"
        assert calls[3].startswith("-c import torch, open3d, opengs_fusion")


def _entrypoint(tmp_path: Path, env: dict[str, str], *cmd: str) -> tuple[str, dict[str, str]]:
    """Run docker/entrypoint.sh for real with ``cmd`` replaced by a recorder of its environment: (stdout, the
    OPENGS_* variables the command saw)."""
    import sys

    out = tmp_path / "env.txt"
    rec = tmp_path / "opengs-fusion"
    rec.write_text(f'#!/bin/sh\nenv | grep ^OPENGS_ > "{out}" || true\n')
    rec.chmod(0o755)
    base = {k: v for k, v in os.environ.items() if not k.startswith("OPENGS_")}
    r = subprocess.run(["sh", str(ROOT / "docker" / "entrypoint.sh"), str(rec), *cmd], check=True, text=True,
                       capture_output=True, env={**base, "PYTHON": sys.executable, **env})
    seen = dict(line.split("=", 1) for line in out.read_text().splitlines()) if out.exists() else {}
    return r.stdout, seen


def test_the_entrypoint_prints_a_generated_token_or_uses_the_given_one(tmp_path):
    from app.auth import TOKEN_RE

    cmd = ("demo", "--host", "0.0.0.0", "--port", "8080")
    text, seen = _entrypoint(tmp_path, {}, *cmd)
    token = seen["OPENGS_VIEWER_TOKEN"]
    assert TOKEN_RE.fullmatch(token) and token in text  # generated, valid, printed for the user
    assert "-e OPENGS_VIEWER_TOKEN=" in text and "OPENGS_EDITOR_TOKEN" in text  # how to pass one's own
    assert _entrypoint(tmp_path, {}, *cmd)[1]["OPENGS_VIEWER_TOKEN"] != token  # a new one per run
    text, seen = _entrypoint(tmp_path, {"OPENGS_VIEWER_TOKEN": "given-token-123"}, *cmd)
    assert seen == {"OPENGS_VIEWER_TOKEN": "given-token-123"} and "given-token-123" not in text
    text, seen = _entrypoint(tmp_path, {"OPENGS_EDITOR_TOKEN": "editor-token-123"}, *cmd)
    assert seen == {"OPENGS_EDITOR_TOKEN": "editor-token-123"}
    for other in (("demo", "--host", "0.0.0.0", "--no-auth"), ("map", "--data", "x")):
        (tmp_path / "env.txt").unlink(missing_ok=True)
        text, seen = _entrypoint(tmp_path, {}, *other)
        assert seen == {} and text == ""  # nothing generated where no token is needed
