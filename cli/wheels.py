"""Which builds of the packages with separate CPU and GPU wheels fit the installed torch and GPU.

Sparse convolution has two backends with one API (``model.nn.spconv_compat`` loads whichever is
installed): spconv publishes one package per CUDA release (``spconv`` is the CPU build;
``spconv-cu118``, ``spconv-cu120``, ``spconv-cu121``, ``spconv-cu124``, ``spconv-cu126`` the CUDA ones,
each pulling the matching ``cumm``; they install the same ``spconv`` module, so at most one may be
present), and its last release (2.3.8) stops at CUDA 12.6 with kernels up to compute capability 9.0.
``spconv-triton`` (module ``spconv_triton``, beside ``spconv`` without collision) runs spconv's
operators as Triton kernels on CUDA and ROCm GPUs, not on the CPU. The rule (:func:`choose`):

- CPU torch -> ``spconv`` (``[cpu]``);
- CUDA torch with a spconv build of its major at or below its version, not above 12.6, whose kernels
  cover the visible GPU -> the newest such build (``[cu118]`` ... ``[cu126]``);
- CUDA 12.7+ or 13.x (no spconv build, minor-version compatibility untested), a GPU newer than the
  build's kernels, or ROCm -> ``spconv-triton`` with spconv's CPU build beside it for CPU tensors
  (``[triton]``; needs torch 2.4+ and Python 3.10+).

``make setup`` asks this module which extra, installs it (plus ``[triton-test]``, spconv-triton and
the triton compiler, beside a CPU torch so the cross-backend test runs), and checks the result.
torchvision (optional: the backbone's deformable convolution uses its kernels when it imports) must
be the release paired with the installed torch.

Standard library only, so that it runs before the project is installed::

    python -m cli.wheels extra [--spconv NAME] [--torch-cuda 12.4] [--torch-hip 6.4] [--capability 9.0]
                                                 # prints the extras to install: cu124
    python -m cli.wheels conflicts [--spconv NAME]   # installed builds to remove first
    python -m cli.wheels torchvision                 # torchvision==X.Y.* for this torch, or nothing
    python -m cli.wheels check                       # exit 1 with a message on a mismatch

The override (``SPCONV=spconv-cu124 make setup``, or ``--spconv``) names any package of
:data:`SPCONV_BUILDS` or ``spconv-triton``; ``cpu`` is short for ``spconv``, ``triton`` for
``spconv-triton``.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import warnings
from dataclasses import dataclass
from importlib import metadata
from typing import Optional, Sequence

__all__ = ["SpconvBuild", "SPCONV_BUILDS", "SPCONV_TRITON", "TRITON_TEST_EXTRA", "WheelError", "Choice",
           "parse_version", "parse_cuda", "choose", "choice_for_torch", "setup_extras", "spconv_mismatch",
           "installed_spconv", "conflicting_dists", "torchvision_spec", "SPCONV_ENV"]

SPCONV_ENV = "SPCONV"
"""Environment (and make) variable that overrides the choice of spconv build."""

TRITON_TEST_EXTRA = "triton-test"
"""The extra that puts spconv-triton and the triton compiler beside a CPU torch (tests only)."""

SPCONV_LAST_CUDA = (12, 6)
"""The newest CUDA any spconv build was made for (spconv 2.3.8, December 2024)."""


class WheelError(ValueError):
    """No build fits, or the override names an unknown one."""


@dataclass(frozen=True)
class SpconvBuild:
    """One sparse-convolution distribution.

    Attributes:
        package: distribution name on the package index (``spconv``, ``spconv-cu124``, ``spconv-triton``).
        version: the version specifier the project installs (``>=2.3.8``).
        cuda: CUDA release it was compiled for, ``(major, minor)``; None for the CPU build and spconv-triton.
        extra: the project's optional-dependency group that installs it (``cpu``, ``cu124``, ``triton``).
        max_arch: the newest compute capability its kernels were compiled for (CUDA builds: spconv's
            release builds use cumm's full list for CUDA >= 11.8, which ends at 9.0); None: no limit.
    """

    package: str
    version: str
    cuda: Optional[tuple[int, int]]
    extra: str
    max_arch: Optional[tuple[int, int]] = None

    @property
    def requirement(self) -> str:
        return f"{self.package}{self.version}"

    @property
    def is_triton(self) -> bool:
        return self.package == SPCONV_TRITON.package

    @property
    def cumm(self) -> str:
        """The cumm distribution it depends on (same suffix; the CPU build's for spconv-triton)."""
        return "cumm" if self.is_triton else "cumm" + self.package[len("spconv"):]

    @property
    def keeps(self) -> frozenset[str]:
        """The spconv / cumm distributions that belong to it (spconv-triton: also spconv's CPU build)."""
        own = {self.package, self.cumm} | ({"spconv"} if self.is_triton else set())
        return frozenset(own)


_HOPPER = (9, 0)
SPCONV_BUILDS: tuple[SpconvBuild, ...] = (
    SpconvBuild("spconv", ">=2.3.8", None, "cpu"),
    SpconvBuild("spconv-cu118", ">=2.3.8", (11, 8), "cu118", _HOPPER),
    SpconvBuild("spconv-cu120", ">=2.3.6", (12, 0), "cu120", _HOPPER),   # 2.3.6 is the last release for CUDA 12.0
    SpconvBuild("spconv-cu121", ">=2.3.8", (12, 1), "cu121", _HOPPER),
    SpconvBuild("spconv-cu124", ">=2.3.8", (12, 4), "cu124", _HOPPER),
    SpconvBuild("spconv-cu126", ">=2.3.8", (12, 6), "cu126", _HOPPER),
)
"""Every spconv build the project knows, CPU first, then CUDA releases in increasing order (the package
index has spconv 2.3.8 for these, 2.3.6 for CUDA 12.0)."""

SPCONV_TRITON = SpconvBuild("spconv-triton", ">=1.0.0", None, "triton")
"""spconv's operators in Triton (CUDA and ROCm GPUs); its extra also installs spconv's CPU build."""

TRITON_MIN_TORCH = (2, 4)
TRITON_MIN_PYTHON = (3, 10)

_BY_NAME = {b.package: b for b in (*SPCONV_BUILDS, SPCONV_TRITON)}
_ALIASES = {"cpu": "spconv", "triton": "spconv-triton"}


@dataclass(frozen=True)
class Choice:
    """The build for a machine and why (printed by ``make setup``, recorded in each run's config.json)."""

    build: SpconvBuild
    reason: str

    def record(self) -> dict:
        """A JSON-ready summary."""
        return {"package": self.build.package, "requirement": self.build.requirement, "extra": self.build.extra,
                "backend": "triton" if self.build.is_triton else "spconv", "reason": self.reason}


def parse_version(version: Optional[str], what: str = "CUDA") -> Optional[tuple[int, int]]:
    """``"12.4"`` -> ``(12, 4)`` (also ``"12.4.1"``, ``"6.4.43484-123"``); None or ``""`` -> None."""
    if not version:
        return None
    m = re.match(r"\s*(\d+)\.(\d+)", version)
    if m is None:
        raise WheelError(f"cannot read the {what} version {version!r} (expected e.g. '12.4')")
    return int(m.group(1)), int(m.group(2))


def parse_cuda(version: Optional[str]) -> Optional[tuple[int, int]]:
    """``"12.4"`` -> ``(12, 4)``; None or ``""`` (a CPU torch) -> None."""
    if version and re.fullmatch(r"\s*(\d+)\.(\d+)(?:\.\d+)?\s*", version) is None:
        raise WheelError(f"cannot read the CUDA version {version!r} (expected e.g. '12.4')")
    return parse_version(version)


def _fmt(v: tuple[int, int]) -> str:
    return f"{v[0]}.{v[1]}"


def _triton(reason: str, torch_version: Optional[str], python: tuple[int, int]) -> Choice:
    """spconv-triton, after checking it can install beside this torch and Python."""
    tv = parse_version(torch_version, "torch") if torch_version and torch_version != "?" else None
    if tv is not None and tv < TRITON_MIN_TORCH:
        raise WheelError(f"{reason}, and spconv-triton needs torch >= {_fmt(TRITON_MIN_TORCH)} (this is "
                         f"{torch_version}): install a newer torch, or a torch built for CUDA 11.8-12.6")
    if python < TRITON_MIN_PYTHON:
        raise WheelError(f"{reason}, and spconv-triton needs Python >= {_fmt(TRITON_MIN_PYTHON)} "
                         f"(this is {_fmt(python)})")
    return Choice(SPCONV_TRITON, reason)


def choose(torch_cuda: Optional[str], override: Optional[str] = None, *, torch_hip: Optional[str] = None,
           capability: Optional[tuple[int, int]] = None, torch_version: Optional[str] = None,
           python: tuple[int, int] = sys.version_info[:2]) -> Choice:
    """The sparse-convolution build for a machine (see the module docstring for the rule).

    Args:
        torch_cuda: ``torch.version.cuda`` (None: no CUDA).
        override: ``SPCONV`` (a package name, ``cpu`` or ``triton``); wins when given.
        torch_hip: ``torch.version.hip`` (set on ROCm builds of torch).
        capability: the GPU's ``torch.cuda.get_device_capability()``; None when none is visible (then
            the build's kernel list is not checked).
        torch_version: ``torch.__version__`` (spconv-triton needs 2.4+; None: not checked).
        python: the interpreter's ``(major, minor)``.
    Raises:
        WheelError: an unknown override, an unreadable version, or no build fits.
    """
    if override:
        name = _ALIASES.get(override.strip(), override.strip())
        if name not in _BY_NAME:
            raise WheelError(f"{SPCONV_ENV}={override!r} is not a known spconv build; valid: "
                             f"cpu, triton, {', '.join(_BY_NAME)}")
        why = f"{SPCONV_ENV}={override}"
        return _triton(why, torch_version, python) if name == SPCONV_TRITON.package else Choice(_BY_NAME[name], why)
    if torch_hip:
        return _triton(f"ROCm (HIP {torch_hip}): spconv has no ROCm build", torch_version, python)
    cuda = parse_cuda(torch_cuda)
    if cuda is None:
        return Choice(_BY_NAME["spconv"], "CPU torch: spconv's CPU build")
    if cuda > SPCONV_LAST_CUDA:
        return _triton(f"no spconv build for CUDA {_fmt(cuda)} (spconv's last release stops at CUDA "
                       f"{_fmt(SPCONV_LAST_CUDA)}; running a {_fmt(SPCONV_LAST_CUDA)} build on it is untested)",
                       torch_version, python)
    fits = [b for b in SPCONV_BUILDS if b.cuda is not None and b.cuda[0] == cuda[0] and b.cuda <= cuda]
    if not fits:
        known = ", ".join(f"{b.package} (CUDA {_fmt(b.cuda)})" for b in SPCONV_BUILDS if b.cuda)
        raise WheelError(f"no spconv build for CUDA {_fmt(cuda)} (torch.version.cuda = {torch_cuda}), and "
                         f"spconv-triton needs torch >= {_fmt(TRITON_MIN_TORCH)}, which has no build for it; "
                         f"known builds: {known}. Install a torch built for one of these, or build spconv "
                         f"from source and set {SPCONV_ENV}= to the package you installed.")
    build = fits[-1]
    if capability is not None and build.max_arch is not None and tuple(capability) > build.max_arch:
        return _triton(f"the GPU's compute capability {_fmt(capability)} is newer than {build.package}'s "
                       f"kernels (up to {_fmt(build.max_arch)})", torch_version, python)
    how = "matches" if build.cuda == cuda else "is the newest build of the same CUDA major not above"
    gpu = f", its kernels cover compute capability {_fmt(capability)}" if capability is not None else ""
    return Choice(build, f"{build.package} {how} CUDA {_fmt(cuda)}{gpu}")


def setup_extras(choice: Choice, torch_cuda: Optional[str], torch_hip: Optional[str],
                 torch_version: Optional[str], system: str = platform.system(),
                 python: tuple[int, int] = sys.version_info[:2]) -> list[str]:
    """The project extras ``make setup`` installs for ``choice``: its own, plus :data:`TRITON_TEST_EXTRA`
    beside a CPU torch where spconv-triton and triton install (Linux, torch 2.4+, Python 3.10+), so that
    the test of loading checkpoints across backends runs. Never beside a CUDA or ROCm torch: those
    bring their own triton (the CUDA wheel would overwrite ROCm's)."""
    extras = [choice.build.extra]
    tv = parse_version(torch_version, "torch") if torch_version and torch_version != "?" else None
    if (choice.build.cuda is None and not choice.build.is_triton and not torch_cuda and not torch_hip
            and system == "Linux" and python >= TRITON_MIN_PYTHON and (tv is None or tv >= TRITON_MIN_TORCH)):
        extras.append(TRITON_TEST_EXTRA)
    return extras


def spconv_mismatch(torch_version: str, torch_cuda: Optional[str], installed: Sequence[str], *,
                    torch_hip: Optional[str] = None, capability: Optional[tuple[int, int]] = None,
                    override: Optional[str] = None) -> Optional[str]:
    """Why the installed sparse-convolution distributions cannot run with this torch, or None when they can.

    Args:
        torch_version: ``torch.__version__``, for the message.
        torch_cuda: ``torch.version.cuda`` (None for a CPU or ROCm build).
        installed: names of the installed spconv distributions (see :func:`installed_spconv`).
        torch_hip: ``torch.version.hip`` (ROCm builds).
        capability: the visible GPU's compute capability (None: none visible, not checked).
        override: ``SPCONV`` as given to :func:`choose`.
    """
    cuda = parse_cuda(torch_cuda)
    device = f"CUDA {torch_cuda}" if cuda else (f"ROCm {torch_hip}" if torch_hip else "CPU build, no CUDA")
    torch_desc = f"torch {torch_version} ({device})"
    names = sorted(set(installed))
    triton = SPCONV_TRITON.package in names
    builds = [n for n in names if n != SPCONV_TRITON.package]
    try:
        want: Optional[Choice] = choose(torch_cuda, override, torch_hip=torch_hip, capability=capability,
                                        torch_version=torch_version)
    except WheelError as exc:
        want = None
        if not names:
            return str(exc)
    if want is not None and want.build.is_triton:
        other = [n for n in builds if n not in want.build.keeps]
        if cuda is None and not torch_hip:
            return (f"spconv-triton ({want.reason}) runs on GPUs only, but {torch_desc} has none: "
                    f"install spconv's CPU build (`make setup` without {SPCONV_ENV})")
        if not triton:
            return (f"spconv-triton is not installed for {torch_desc} ({want.reason}): "
                    f"`pip install -e '.[triton]'` (or `make setup`)")
        if other:
            return (f"{', '.join(other)} is installed beside spconv-triton for {torch_desc} ({want.reason}), and "
                    f"would be used instead of it: `pip uninstall -y {' '.join(other)}` (or `make setup`)")
        return None
    remove = builds + [_BY_NAME[n].cumm for n in builds if n in _BY_NAME]
    fix = (f"run `pip uninstall -y {' '.join(remove)}` and `pip install '{want.build.requirement}'` "
           f"(or `make setup`)") if want else "see the message above"
    if not builds:
        need = f"`pip install '{want.build.requirement}'`" if want else "see above"
        return f"no spconv is installed for {torch_desc}: {need}"
    if len(builds) > 1:
        return (f"several spconv builds are installed at once ({', '.join(builds)}); they overwrite the same "
                f"files. For {torch_desc}: {fix}")
    build = _BY_NAME.get(builds[0])
    if build is None:
        return None  # a build this table does not know (e.g. from source): trust the user
    if build.cuda is None and (cuda is not None or torch_hip):
        return (f"{build.package} is the CPU build, but {torch_desc} trains on the GPU: sparse convolutions would "
                f"not accept GPU tensors. {fix}")
    if build.cuda is not None and cuda is None:
        return (f"{build.package} is a CUDA {_fmt(build.cuda)} build, but {torch_desc} has no "
                f"CUDA. {fix}")
    if build.cuda is not None and cuda is not None and build.cuda[0] != cuda[0]:
        return (f"{build.package} is built for CUDA {_fmt(build.cuda)}, but {torch_desc} uses "
                f"another CUDA major. {fix}")
    return None


def _dists(prefix: str, triton: bool = False) -> list[str]:
    pat = re.compile(rf"^{prefix}(-cu\d+{'|-triton' if triton else ''})?$")
    names = set()
    for d in metadata.distributions():
        name = (d.metadata["Name"] or "").lower().replace("_", "-")
        if pat.match(name):
            names.add(name)
    return sorted(names)


def installed_spconv() -> list[str]:
    """Names of the installed sparse-convolution distributions (``spconv``, ``spconv-cu124``, ``spconv-triton``)."""
    return _dists("spconv", triton=True)


def conflicting_dists(chosen: SpconvBuild, installed: Sequence[str]) -> list[str]:
    """Installed spconv / cumm distributions that do not belong to ``chosen`` (to uninstall first).
    spconv-triton never conflicts: it installs its own module."""
    keep = chosen.keeps | {SPCONV_TRITON.package}
    return sorted(n for n in set(installed) if n not in keep)


def torchvision_spec(torch_version: str) -> Optional[str]:
    """The torchvision release paired with a torch version (``2.5.1+cu124`` -> ``torchvision==0.20.*``):
    since torch 2.0 each torch ``2.N`` has torchvision ``0.(N+15)``. None for torch before 2.0."""
    m = re.match(r"(\d+)\.(\d+)", torch_version)
    if m is None or int(m.group(1)) != 2:
        return None
    return f"torchvision==0.{int(m.group(2)) + 15}.*"


@dataclass(frozen=True)
class _TorchInfo:
    version: str
    cuda: Optional[str]
    hip: Optional[str]
    capability: Optional[tuple[int, int]]   # the first visible GPU's

    def describe(self) -> str:
        gpu = f", GPU sm_{self.capability[0]}{self.capability[1]}" if self.capability else ""
        return (f"torch {self.version} (CUDA {self.cuda or 'none'}" + (f", ROCm {self.hip}" if self.hip else "")
                + f"{gpu})")


def _torch() -> _TorchInfo:
    try:
        with warnings.catch_warnings():   # before numpy is installed torch warns that it misses it
            warnings.simplefilter("ignore")
            import torch
    except ImportError as exc:
        raise WheelError("torch is not installed: install torch first (make setup does)") from exc
    hip = getattr(torch.version, "hip", None)
    cap = tuple(torch.cuda.get_device_capability(0)) if torch.cuda.is_available() else None
    return _TorchInfo(torch.__version__, torch.version.cuda, hip, cap)  # type: ignore[arg-type]


def choice_for_torch(override: Optional[str] = None) -> Choice:
    """:func:`choose` for the installed torch and the first visible GPU (``override`` default: ``$SPCONV``)."""
    t = _torch()
    return choose(t.cuda, override if override is not None else os.environ.get(SPCONV_ENV) or None,
                  torch_hip=t.hip, capability=t.capability, torch_version=t.version)


def _log(msg: str) -> None:
    print(f"[wheels] {msg}", file=sys.stderr)


def _cmd_extra(args: argparse.Namespace) -> int:
    if args.torch_cuda is not None or args.torch_hip is not None:
        cap = parse_version(args.capability, "compute capability") if args.capability else None
        t = _TorchInfo(args.torch_version or "?", args.torch_cuda or None, args.torch_hip or None, cap)
    else:
        t = _torch()
    choice = choose(t.cuda, args.spconv, torch_hip=t.hip, capability=t.capability, torch_version=t.version)
    extras = setup_extras(choice, t.cuda, t.hip, t.version)
    how = f"override {SPCONV_ENV}={args.spconv}" if args.spconv else "chosen for this torch"
    _log(f"{t.describe()} -> {choice.build.requirement}: {choice.reason} ({how}; extras "
         f"[{','.join(extras)}])")
    print(",".join(extras))
    return 0


def _cmd_conflicts(args: argparse.Namespace) -> int:
    build = choice_for_torch(args.spconv or "").build
    bad = conflicting_dists(build, installed_spconv() + _dists("cumm"))
    if bad:
        _log(f"removing {' '.join(bad)} (they do not belong to {build.package})")
    print(" ".join(bad))
    return 0


def _cmd_torchvision(args: argparse.Namespace) -> int:
    t = _torch()
    want = args.mode
    if want == "auto":
        want = "yes" if t.cuda else "no"
    spec = torchvision_spec(t.version) if want == "yes" else None
    _log(f"torchvision: {spec or 'not installed'} (TORCHVISION={args.mode}, torch {t.version}, "
         f"CUDA {t.cuda or 'none'})")
    print(spec or "")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    t = _torch()
    installed = installed_spconv()
    problem = spconv_mismatch(t.version, t.cuda, installed, torch_hip=t.hip, capability=t.capability,
                              override=args.spconv)
    if args.spconv and not problem:
        chosen = choose(t.cuda, args.spconv, torch_hip=t.hip, torch_version=t.version).build
        if chosen.package not in installed:
            problem = f"{SPCONV_ENV}={args.spconv} asks for {chosen.package}, but installed is {installed}"
    if problem:
        print(f"[wheels] MISMATCH: {problem}", file=sys.stderr)
        return 1
    import torch

    gpus = torch.cuda.device_count() if (t.cuda or t.hip) else 0
    choice = choose(t.cuda, args.spconv, torch_hip=t.hip, capability=t.capability, torch_version=t.version)
    _log(f"ok: {t.describe()}, {gpus} GPU(s) visible, {', '.join(installed)}; sparse convolution: "
         f"{choice.build.package} ({choice.reason})")
    if (t.cuda or t.hip) and gpus == 0:
        _log("note: torch is a GPU build but sees no GPU (driver missing or CUDA_VISIBLE_DEVICES empty)")
    try:
        tv = metadata.version("torchvision")
    except metadata.PackageNotFoundError:
        tv = None
    if tv is not None:
        try:
            import torchvision  # noqa: F401
            from torchvision.ops import deform_conv2d  # noqa: F401
        except Exception as exc:  # an ABI mismatch raises RuntimeError / OSError, not only ImportError
            _log(f"note: torchvision {tv} is installed but does not import beside torch {t.version} ({exc}); "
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
                       help=f"override: cpu, triton or a package of SPCONV_BUILDS (default: ${SPCONV_ENV})")
        if name == "extra":
            p.add_argument("--torch-cuda", default=None, help="use this torch.version.cuda ('' = CPU) "
                           "instead of the installed torch's")
            p.add_argument("--torch-hip", default=None, help="use this torch.version.hip (a ROCm torch)")
            p.add_argument("--capability", default=None, help="with --torch-cuda: the GPU's compute "
                           "capability, e.g. 10.0 (default: not checked)")
            p.add_argument("--torch-version", default=None, help="with --torch-cuda: torch.__version__")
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
