"""The one place where a run's ``device`` is checked: :func:`resolve_device`.

A run (``TrainConfig.device``), :func:`~torchrl_dali.agent.make_agent` and
:func:`~torchrl_dali.evaluation.rollouts.runs.load_run` resolve their ``device=`` here, before any work, so that
``device=cuda`` on a machine without CUDA fails at once with a message that says so.

>>> resolve_device("cpu")
device(type='cpu')
>>> resolve_device("cuda:99")  # without CUDA: "... CUDA is not available on this machine ..."
Traceback (most recent call last):
...
ValueError: device 'cuda:99' is not available: ...
>>> resolve_device("gpu")
Traceback (most recent call last):
...
ValueError: invalid device 'gpu' ...
"""

from __future__ import annotations

import torch

__all__ = ["resolve_device", "same_device", "DEVICE_TYPES"]

#: Device types a run may use (``meta`` has no data: tests build on it directly with ``Agent.to``).
DEVICE_TYPES = ("cpu", "cuda", "mps")


def resolve_device(device: str | torch.device) -> torch.device:
    """``device`` as a :class:`torch.device` that exists on this machine (``"cuda"`` -> ``cuda:<current>``).

    Raises:
        ValueError: not a device name (e.g. ``"gpu"``), a type other than :data:`DEVICE_TYPES`, CUDA (or MPS)
            not available, or a CUDA index beyond the visible devices; the message names the device.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("gpu")
        Traceback (most recent call last):
        ...
        ValueError: invalid device 'gpu' ...
    """
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(
            f"invalid device {device!r} ({error}); allowed are 'cpu', 'cuda', 'cuda:<index>' and 'mps'"
        ) from None
    if resolved.type not in DEVICE_TYPES:
        raise ValueError(f"unsupported device {device!r}; allowed device types are {list(DEVICE_TYPES)}")
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            build = f"torch built for CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only torch build"
            raise ValueError(
                f"device {str(device)!r} is not available: CUDA is not available on this machine "
                f"(torch.cuda.is_available() is False; {build}); use device=cpu"
            )
        count = torch.cuda.device_count()
        index = torch.cuda.current_device() if resolved.index is None else resolved.index
        if index >= count:
            raise ValueError(f"device {str(device)!r} is not available: this machine has {count} CUDA device(s)")
        return torch.device("cuda", index)
    if resolved.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(
            f"device {str(device)!r} is not available: MPS is not available on this machine; use device=cpu"
        )
    return resolved


def same_device(actual: torch.device, wanted: torch.device) -> bool:
    """Whether a tensor on ``actual`` is on ``wanted`` (``cuda`` without an index matches every ``cuda:i``)."""
    actual, wanted = torch.device(actual), torch.device(wanted)
    return actual.type == wanted.type and (wanted.index is None or actual.index in (None, wanted.index))
