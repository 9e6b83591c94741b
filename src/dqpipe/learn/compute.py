"""What computes a training run: its device, the encoder's numeric precision, torch threads and processor.

A seeded run repeats bit for bit only on the same kind of machine. ``sac.precision: auto`` trains the image
encoder in bf16 where the hardware computes bf16 natively (oneDNN bf16, e.g. AMX, on a CPU; bf16 CUDA) and in
fp32 elsewhere; the two differ in every update, and in speed about 2× on this project's CPUs. So a stage
records what it ran on (``summary.json``'s ``compute``, :mod:`dqpipe.compute_record`), the aggregate report
keeps runs of different precision apart, and ``sac.precision: bf16`` where there is no native bf16 is refused
instead of quietly training in fp32.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import torch as th
from stable_baselines3.common.utils import get_device

from dqpipe.config import SacParams
from dqpipe.errors import ConfigError
from dqpipe.learn.policy import bf16_supported


def resolve_precision(precision: str, device: th.device | str) -> str:
    """``sac.precision`` (auto | bf16 | fp32) on ``device`` → the precision the encoder computes in (bf16 | fp32).

    Raises ``ConfigError`` for bf16 where ``device`` has no native bf16 (emulated bf16 would be slower than fp32)."""
    native = bf16_supported(device)
    if precision == "bf16" and not native:
        raise ConfigError(
            f"sac.precision=bf16 but this machine's {th.device(device).type} has no native bf16 (oneDNN bf16, e.g. AMX, "
            "on a CPU): set sac.precision=fp32 (a configuration of its own) or auto, or run on a machine with bf16")
    return "bf16" if precision in ("auto", "bf16") and native else "fp32"


def processor_name() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; elsewhere ``platform.processor()``), or ``unknown``."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def resolve_device(name: str) -> th.device:
    """The torch device ``sac.device`` names (``auto``: CUDA where present, else the CPU). An explicit ``cuda`` where
    torch sees none is a ConfigError: SB3 would fall back to the CPU without a word, and train for days."""
    if name.startswith("cuda") and not th.cuda.is_available():
        raise ConfigError(f"sac.device={name} but torch {th.__version__} sees no CUDA device: set sac.device=auto "
                          "(or cpu), or install torch's CUDA build (README: Install)")
    return get_device(name)


def describe(sac: SacParams) -> dict:
    """The record of what computes a run with ``sac``: device (cpu | cuda), precision (bf16 | fp32), torch threads,
    torch version, processor and CPU count. Equal records: the same kind of computation. (The other packages'
    versions are a record of their own, :func:`dqpipe.compute_record.package_versions`: a numpy bump is no other
    kind of machine.)"""
    device = resolve_device(sac.device)
    record = {"device": device.type, "precision": resolve_precision(sac.precision, device),
              "torch_threads": int(sac.torch_threads), "torch": th.__version__,
              "processor": processor_name(), "cpus": os.cpu_count()}
    if device.type == "cuda":
        record["gpu"] = th.cuda.get_device_name(device)
    return record


def main(argv: list[str] | None = None) -> int:
    """``python -m dqpipe.learn.compute [PRECISION [DEVICE]]``: the precision this machine computes
    ``sac.precision=PRECISION`` (default auto) in on DEVICE (default auto), or the one-line refusal (exit 2)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("precision", nargs="?", default="auto", choices=("auto", "bf16", "fp32"))
    parser.add_argument("device", nargs="?", default="auto")
    args = parser.parse_args(argv)
    try:
        print(resolve_precision(args.precision, resolve_device(args.device)))
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
