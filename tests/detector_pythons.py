"""Interpreters a user might set as the detector Python by mistake, made in a temporary folder."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
from pathlib import Path


def python_without_torch(folder: Path) -> Path:
    """A venv of this interpreter's Python that sees every package of the project's venv but torch
    (numpy, opencv and the rest are there, so the worker gets as far as importing torch)."""
    venv = folder / "venv-without-torch"
    subprocess.run([sys._base_executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    ours = Path(sysconfig.get_paths()["purelib"])
    visible = folder / "site-without-torch"
    visible.mkdir()
    for entry in ours.iterdir():
        if not entry.name.lower().startswith(("torch", "functorch")):
            (visible / entry.name).symlink_to(entry)
    site = next((venv / "lib").glob("python3*/site-packages"))
    (site / "project.pth").write_text(f"{visible}\n")
    return venv / "bin" / "python"


def python_with_hello(folder: Path, protocol: int) -> Path:
    """An "interpreter" that greets in another protocol version and then waits."""
    script = folder / f"python-protocol-{protocol}"
    script.write_text("#!/bin/sh\n"
                      f"echo '{{\"type\": \"hello\", \"protocol\": {protocol}, \"device\": \"cpu\", \"model\": null}}'\n"
                      "exec sleep 30\n")
    script.chmod(0o755)
    return script
