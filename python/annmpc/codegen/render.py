"""Jinja2 rendering of the plain-data contexts (a whole folder is written by fileio.atomic_dir)."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import jinja2


def template_dir() -> Path:
    return Path(str(resources.files("annmpc.codegen_data")))


def firmware_dir() -> Path:
    return Path(str(resources.files("annmpc.firmware_c")))


def environment() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(template_dir())),
        undefined=jinja2.StrictUndefined,        # a missing context value is an error, never ""
        trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True, autoescape=False)


def render(env: jinja2.Environment, template: str, ctx: dict) -> str:
    text = env.get_template(template).render(**ctx)
    # No trailing blanks, exactly one final newline: byte-stable output.
    lines = [ln.rstrip() for ln in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    return "\n".join(lines) + "\n"
