"""Only what pyproject.toml cannot say: the package list is every ``evtele*``
package found on disk plus ``evtele.robots``, the top-level robots/ folder
mapped into the package (see ``[tool.setuptools.package-dir]``), with one
data-only package per robot folder so that setuptools ships their files."""

from pathlib import Path

from setuptools import find_packages, setup

robots = sorted(p.name for p in Path(__file__).parent.joinpath("robots").iterdir() if p.is_dir())
setup(
    packages=[
        *find_packages(include=["evtele*"]),
        "evtele.robots",
        *(f"evtele.robots.{name}" for name in robots),
    ]
)
