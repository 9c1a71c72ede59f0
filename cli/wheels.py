"""Which builds of the packages with separate CPU and CUDA wheels fit the installed torch.

spconv publishes one package per CUDA release (``spconv`` is the CPU build; ``spconv-cu118``,
``spconv-cu120``, ``spconv-cu121``, ``spconv-cu124``, ``spconv-cu126`` the CUDA ones, each pulling the
matching ``cumm``), and they install the same ``spconv`` module, so exactly one must be present and it
must match ``torch.version.cuda``. ``make setup`` asks this module which one, installs it as the
project's extra of the same name (``pyproject.toml``), and checks the result. torchvision (optional:
the backbone's deformable convolution uses its kernels when it imports) must be the release paired
with the installed torch.

Standard library only, so that it runs before the project is installed::

    python -m cli.wheels extra [--spconv NAME] [--torch-cuda 12.4]   # prints the extra to install: cu124
    python -m cli.wheels conflicts [--spconv NAME]                    # installed builds to remove first
    python -m cli.wheels torchvision                                  # torchvision==X.Y.* for this torch, or nothing
    python -m cli.wheels check                                        # exit 1 with a message on a mismatch

The override (``SPCONV=spconv-cu124 make setup``, or ``--spconv``) names any package of
:data:`SPCONV_BUILDS`; ``cpu`` is short for ``spconv``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import warnings
from dataclasses import dataclass
from importlib import metadata
from typing import Optional, Sequence

__all__ = ["SpconvBuild", "SPCONV_BUILDS", "WheelError", "parse_cuda", "spconv_for_cuda", "choose_spconv",
           "spconv_mismatch", "installed_spconv", "conflicting_dists", "torchvision_spec", "SPCONV_ENV"]

SPCONV_ENV = "SPCONV"
"""Environment (and make) variable that overrides the choice of spconv build."""


class WheelError(ValueError):
    """No build fits, or the override names an unknown one."""


@dataclass(frozen=True)
class SpconvBuild:
    """One spconv distribution.

    Attributes:
        package: distribution name on the package index (``spconv``, ``spconv-cu124``).
        version: the version specifier the project installs (``>=2.3.8``).
        cuda: CUDA release it was compiled for, ``(major, minor)``; None for the CPU build.
        extra: the project's optional-dependency group that installs it (``cpu``, ``cu124``).
    """

    package: str
    version: str
    cuda: Optional[tuple[int, int]]
    extra: str

    @property
    def requirement(self) -> str:
        return f"{self.package}{self.version}"

    @property
    def cumm(self) -> str:
        """The cumm distribution it depends on (same suffix)."""
        return "cumm" + self.package[len("spconv"):]


SPCONV_BUILDS: tuple[SpconvBuild, ...] = (
    SpconvBuild("spconv", ">=2.3.8", None, "cpu"),
    SpconvBuild("spconv-cu118", ">=2.3.8", (11, 8), "cu118"),
    SpconvBuild("spconv-cu120", ">=2.3.6", (12, 0), "cu120"),   # 2.3.6 is the last release for CUDA 12.0
    SpconvBuild("spconv-cu121", ">=2.3.8", (12, 1), "cu121"),
    SpconvBuild("spconv-cu124", ">=2.3.8", (12, 4), "cu124"),
    SpconvBuild("spconv-cu126", ">=2.3.8", (12, 6), "cu126"),
)
"""Every build the project knows, CPU first, then CUDA releases in increasing order (the package index
has spconv 2.3.8 for these, 2.3.6 for CUDA 12.0)."""

_BY_NAME = {b.package: b for b in SPCONV_BUILDS}


def parse_cuda(version: Optional[str]) -> Optional[tuple[int, int]]:
    """``"12.4"`` -> ``(12, 4)``; None or ``""`` (a CPU torch) -> None."""
    if not version:
        return None
    m = re.fullmatch(r"\s*(\d+)\.(\d+)(?:\.\d+)?\s*", version)
    if m is None:
        raise WheelError(f"cannot read the CUDA version {version!r} (expected e.g. '12.4')")
    return int(m.group(1)), int(m.group(2))


def spconv_for_cuda(torch_cuda: Optional[str]) -> SpconvBuild:
    """The spconv build for a torch whose ``torch.version.cuda`` is ``torch_cuda`` (None: CPU torch).

    The newest build of the same CUDA major whose minor is not above torch's (CUDA keeps binary
    compatibility within a major: a cu126 build runs under CUDA 12.8). Raises WheelError when no
    build of that major exists (CUDA 13, or 11 before 11.8).
    """
    cuda = parse_cuda(torch_cuda)
    if cuda is None:
        return _BY_NAME["spconv"]
    fits = [b for b in SPCONV_BUILDS if b.cuda is not None and b.cuda[0] == cuda[0] and b.cuda <= cuda]
    if not fits:
        known = ", ".join(f"{b.package} (CUDA {b.cuda[0]}.{b.cuda[1]})" for b in SPCONV_BUILDS if b.cuda)
        raise WheelError(f"no spconv build for CUDA {cuda[0]}.{cuda[1]} (torch.version.cuda = {torch_cuda}); "
                         f"known builds: {known}. Install a torch built for one of these, or build spconv "
                         f"from source and set {SPCONV_ENV}= to the package you installed.")
    return fits[-1]


def choose_spconv(torch_cuda: Optional[str], override: Optional[str] = None) -> SpconvBuild:
    """``override`` (a package of :data:`SPCONV_BUILDS`, or ``cpu``) when given, else
    :func:`spconv_for_cuda`. An unknown override raises WheelError listing the valid names."""
    if override:
        name = "spconv" if override.strip() == "cpu" else override.strip()
        if name not in _BY_NAME:
            raise WheelError(f"{SPCONV_ENV}={override!r} is not a known spconv build; valid: "
                             f"cpu, {', '.join(_BY_NAME)}")
        return _BY_NAME[name]
    return spconv_for_cuda(torch_cuda)


def spconv_mismatch(torch_version: str, torch_cuda: Optional[str], installed: Sequence[str]) -> Optional[str]:
    """Why the installed spconv distributions cannot run with this torch, or None when they can.

    Args:
        torch_version: ``torch.__version__``, for the message.
        torch_cuda: ``torch.version.cuda`` (None for a CPU build).
        installed: names of the installed spconv distributions (see :func:`installed_spconv`).
    """
    cuda = parse_cuda(torch_cuda)
    torch_desc = f"torch {torch_version} (" + (f"CUDA {torch_cuda}" if cuda else "CPU build, no CUDA") + ")"
    names = sorted(set(installed))
    try:
        want = spconv_for_cuda(torch_cuda).package
    except WheelError as exc:
        want = None
        if not names:
            return str(exc)
    remove = names + [_BY_NAME[n].cumm for n in names if n in _BY_NAME]
    fix = (f"run `pip uninstall -y {' '.join(remove)}` and `pip install '{_BY_NAME[want].requirement}'` "
           f"(or `make setup`)") if want else "see the message above"
    if not names:
        return f"no spconv is installed for {torch_desc}: `pip install '{_BY_NAME[want].requirement}'`"
    if len(names) > 1:
        return (f"several spconv builds are installed at once ({', '.join(names)}); they overwrite the same "
                f"files. For {torch_desc}: {fix}")
    build = _BY_NAME.get(names[0])
    if build is None:
        return None  # a build this table does not know (e.g. from source): trust the user
    if build.cuda is None and cuda is not None:
        return (f"{build.package} is the CPU build, but {torch_desc} trains on CUDA: sparse convolutions would "
                f"not accept CUDA tensors. {fix}")
    if build.cuda is not None and cuda is None:
        return (f"{build.package} is a CUDA {build.cuda[0]}.{build.cuda[1]} build, but {torch_desc} has no "
                f"CUDA. {fix}")
    if build.cuda is not None and cuda is not None and build.cuda[0] != cuda[0]:
        return (f"{build.package} is built for CUDA {build.cuda[0]}.{build.cuda[1]}, but {torch_desc} uses "
                f"another CUDA major. {fix}")
    return None


def _dists(prefix: str) -> list[str]:
    pat = re.compile(rf"^{prefix}(-cu\d+)?$")
    names = set()
    for d in metadata.distributions():
        name = (d.metadata["Name"] or "").lower().replace("_", "-")
        if pat.match(name):
            names.add(name)
    return sorted(names)


def installed_spconv() -> list[str]:
    """Names of the installed spconv distributions (``spconv``, ``spconv-cu124``, ...)."""
    return _dists("spconv")


def conflicting_dists(chosen: SpconvBuild, installed: Sequence[str]) -> list[str]:
    """Installed spconv / cumm distributions other than ``chosen`` and its cumm (to uninstall first)."""
    keep = {chosen.package, chosen.cumm}
    return sorted(n for n in set(installed) if n not in keep)


def torchvision_spec(torch_version: str) -> Optional[str]:
    """The torchvision release paired with a torch version (``2.5.1+cu124`` -> ``torchvision==0.20.*``):
    since torch 2.0 each torch ``2.N`` has torchvision ``0.(N+15)``. None for torch before 2.0."""
    m = re.match(r"(\d+)\.(\d+)", torch_version)
    if m is None or int(m.group(1)) != 2:
        return None
    return f"torchvision==0.{int(m.group(2)) + 15}.*"


def _torch() -> tuple[str, Optional[str]]:
    try:
        with warnings.catch_warnings():   # before numpy is installed torch warns that it misses it
            warnings.simplefilter("ignore")
            import torch
    except ImportError as exc:
        raise WheelError("torch is not installed: install torch first (make setup does)") from exc
    return torch.__version__, torch.version.cuda


def _log(msg: str) -> None:
    print(f"[wheels] {msg}", file=sys.stderr)


def _cmd_extra(args: argparse.Namespace) -> int:
    version, cuda = (args.torch_version or "?", args.torch_cuda or None) if args.torch_cuda is not None else _torch()
    build = choose_spconv(cuda, args.spconv)
    how = f"{SPCONV_ENV}={args.spconv}" if args.spconv else "chosen from torch.version.cuda"
    _log(f"torch {version} (CUDA {cuda or 'none'}) -> {build.requirement} ({how}; extra [{build.extra}])")
    print(build.extra)
    return 0


def _cmd_conflicts(args: argparse.Namespace) -> int:
    _, cuda = _torch()
    build = choose_spconv(cuda, args.spconv)
    bad = conflicting_dists(build, installed_spconv() + _dists("cumm"))
    if bad:
        _log(f"removing {' '.join(bad)} (another build than {build.package})")
    print(" ".join(bad))
    return 0


def _cmd_torchvision(args: argparse.Namespace) -> int:
    version, cuda = _torch()
    want = args.mode
    if want == "auto":
        want = "yes" if cuda else "no"
    spec = torchvision_spec(version) if want == "yes" else None
    _log(f"torchvision: {spec or 'not installed'} (TORCHVISION={args.mode}, torch {version}, "
         f"CUDA {cuda or 'none'})")
    print(spec or "")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    version, cuda = _torch()
    installed = installed_spconv()
    problem = spconv_mismatch(version, cuda, installed)
    if args.spconv and not problem:
        chosen = choose_spconv(cuda, args.spconv)
        if installed != [chosen.package]:
            problem = f"{SPCONV_ENV}={args.spconv} asks for {chosen.package}, but installed is {installed}"
    if problem:
        print(f"[wheels] MISMATCH: {problem}", file=sys.stderr)
        return 1
    import torch

    gpus = torch.cuda.device_count() if cuda else 0
    _log(f"ok: torch {version} (CUDA {cuda or 'none'}, {gpus} GPU(s) visible), {', '.join(installed)}")
    if cuda and gpus == 0:
        _log("note: torch is a CUDA build but sees no GPU (driver missing or CUDA_VISIBLE_DEVICES empty)")
    try:
        tv = metadata.version("torchvision")
    except metadata.PackageNotFoundError:
        tv = None
    if tv is not None:
        try:
            import torchvision  # noqa: F401
            from torchvision.ops import deform_conv2d  # noqa: F401
        except Exception as exc:  # an ABI mismatch raises RuntimeError / OSError, not only ImportError
            _log(f"note: torchvision {tv} is installed but does not import beside torch {version} ({exc}); "
                 f"the model uses its plain deformable convolution")
        else:
            _log(f"ok: torchvision {tv}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cli.wheels", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    for name, func in (("extra", _cmd_extra), ("conflicts", _cmd_conflicts), ("check", _cmd_check)):
        p = sub.add_parser(name)
        p.set_defaults(func=func)
        p.add_argument("--spconv", default=os.environ.get(SPCONV_ENV) or None,
                       help=f"override: cpu or a package of SPCONV_BUILDS (default: ${SPCONV_ENV})")
        if name == "extra":
            p.add_argument("--torch-cuda", default=None, help="use this torch.version.cuda ('' = CPU) "
                           "instead of the installed torch's")
            p.add_argument("--torch-version", default=None, help=argparse.SUPPRESS)
    p = sub.add_parser("torchvision")
    p.set_defaults(func=_cmd_torchvision)
    p.add_argument("mode", nargs="?", choices=["auto", "yes", "no"], default=os.environ.get("TORCHVISION") or "auto")
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except WheelError as exc:
        print(f"[wheels] error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
