"""Training checkpoints: one file with modules, optimizers, counters, RNG states, replay buffers, config.

`save_checkpoint` writes atomically: a temporary file in the target's folder, flushed and fsync'ed,
then `os.replace`d onto the target (and the folder fsync'ed), so a crash at any point leaves either
the previous file or the new one at `path`, never a torn one, and no temporary file behind.

`load_checkpoint` checks everything it is asked to restore (names, state-dict keys, tensor shapes,
optimizer parameter groups, replay-buffer kind and capacity) before it changes anything: a file that
is missing, corrupt or does not fit raises `ValueError` naming it, and the modules, optimizers and
buffers are left as they were.

Reading accepts a shipped checkpoint's name (``"pretrained"``) for a path (`shipped.resolve_checkpoint`).

The file is read with `torch.load(weights_only=True)`, so loading a checkpoint (e.g. to evaluate one)
runs no pickled code. Replay buffers are the exception: TorchRL 0.14's `ReplayBuffer.state_dict()`
holds the prioritized sampler's C++ segment trees (`SumSegmentTreeFp32`, `MinSegmentTreeFp32`),
which only a full unpickle restores. Each buffer is therefore stored as its own nested `torch.save`
blob, unpickled (`weights_only=False`) only when that buffer is passed to `load_checkpoint`: restore
buffers only from checkpoints you trust. `ReplayBuffer.dumps(dir)` / `loads(dir)` also exist but write
a folder of memory-mapped files (and copy the trees element by element in Python), which does not fit
a single atomic file.

Provenance: a checkpoint may record the command that made the run (``command``) and the source's git
commit (``git_commit``, None outside a git checkout); `checkpoint_info` returns both (None for files
written before they were recorded).

A *policy file* (`export_policy`, ``policy.pt`` beside a run's ``last.pt``) is the same format with
only what inference needs: the policy networks' state dicts, the config, the counters and the
provenance; no optimizers, replay buffers or RNG states.

RNG states saved and restored: Python's `random`, NumPy's global generator (TorchRL's
`PrioritizedSampler` draws from `np.random` when the buffer has no torch generator, so this matters for
a reproducible resume), an optional `np.random.Generator` (`np_generator=`), torch's CPU generator, and
the CUDA generators when CUDA has been initialized in this process.
"""

from __future__ import annotations

import contextlib
import io
import numbers
import os
import random
import shlex
import subprocess
import tempfile
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torch.optim import Optimizer

from ..legacy import migrate_config
from .shipped import resolve_checkpoint

FORMAT = "helsa-checkpoint"
VERSION = 1
_REQUIRED = ("format", "version", "modules", "optimizers", "counters", "rng", "replay_buffers")
_SAFE_SCALARS = (type(None), bool, int, float, str, bytes)  # exact types: subclasses do not load safely
_SAFE_OBJECTS = (torch.Tensor, torch.Size, torch.dtype, torch.device)
POLICY_MODULES = ("actor", "qnet")  # what `load_helsa_policy` restores: the controller and the upper Q net


def save_checkpoint(
    path: str | os.PathLike,
    *,
    modules: Mapping[str, nn.Module],
    optimizers: Mapping[str, Optimizer],
    counters: Mapping[str, int],
    replay_buffers: Mapping[str, Any] | None = None,
    config: Any = None,
    extra: Mapping[str, Any] | None = None,
    np_generator: np.random.Generator | None = None,
    command: str | None = None,
    git_commit: str | None = None,
) -> Path:
    """Write a checkpoint atomically to `path` (its folder is created); returns the path.

    counters: ints such as frames, updates, episodes. config: a DictConfig, a dataclass or a dict
    (stored resolved, as plain containers). extra: anything `torch.load(weights_only=True)` reads back
    (None, bool, int, float, str, bytes, tensors, and lists/tuples/sets/dicts of them), e.g. an LR
    scheduler's `state_dict()`; anything else raises `TypeError` here rather than at load time.
    command / git_commit: the run's provenance (e.g. `train.run_command`, `source_commit`).
    """
    path = Path(path)
    _check_mapping("modules", modules, nn.Module)
    _check_mapping("optimizers", optimizers, Optimizer)
    counts: dict[str, int] = {}
    for key, value in counters.items():
        if not isinstance(key, str) or isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise TypeError(f"counters must map str to int, got {key!r}: {value!r}")
        counts[key] = int(value)
    config_data = _config_container(config)
    _check_safe(config_data, "config")
    extra_data = dict(extra) if extra is not None else None
    _check_safe(extra_data, "extra")
    buffers = {}
    for name, rb in (replay_buffers or {}).items():
        blob = io.BytesIO()
        torch.save(rb.state_dict(), blob)
        buffers[name] = {"class": type(rb).__qualname__, "capacity": _capacity(rb), "state": blob.getvalue()}

    for key, value in (("command", command), ("git_commit", git_commit)):
        if value is not None and not isinstance(value, str):
            raise TypeError(f"{key} must be a str or None, got {type(value).__name__}")
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "created": time.time(),
        "torch_version": str(torch.__version__),  # a TorchVersion does not load safely
        "modules": {name: module.state_dict() for name, module in modules.items()},
        "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
        "counters": counts,
        "config": config_data,
        "extra": extra_data,
        "rng": _rng_state(np_generator),
        "replay_buffers": buffers,
        "command": command,
        "git_commit": git_commit,
    }
    return _write(path, payload)


def export_policy(
    src: str | os.PathLike, dst: str | os.PathLike, modules: tuple[str, ...] = POLICY_MODULES
) -> Path:
    """Write the policy file of checkpoint `src` to `dst` (atomically): its `modules`' state dicts, config,
    counters, extra and provenance, without optimizers, replay buffers or RNG states; returns `dst`.
    A `src` without one of `modules` raises `ValueError` naming it."""
    src = resolve_checkpoint(src)
    data = _read(src, "cpu")
    command = data.get("command") or _hydra_run_command(src.parent)
    missing = [name for name in modules if name not in data["modules"]]
    if missing:
        raise ValueError(f"checkpoint {src} has no module(s) {missing} (has {sorted(data['modules'])})")
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "created": data.get("created"),
        "torch_version": data.get("torch_version"),
        "modules": {name: data["modules"][name] for name in modules},
        "optimizers": {},
        "counters": dict(data["counters"]),
        "config": data["config"],
        "extra": data["extra"],
        "rng": None,  # a policy file restores no RNG state
        "replay_buffers": {},
        "command": command,
        "git_commit": data.get("git_commit"),
    }
    return _write(Path(dst), payload)


def command_line(overrides: Sequence[str], module: str = "helsa_torchrl.train") -> str:
    """``python -m MODULE override ...``, shell-quoted: the recorded command of a run with these Hydra
    task overrides."""
    return shlex.join(["python", "-m", module, *overrides])


def _hydra_run_command(run_dir: Path) -> str | None:
    """The command of the Hydra run in `run_dir`, from the task overrides Hydra wrote there
    (`.hydra/overrides.yaml`), for checkpoints written before checkpoints recorded their command."""
    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return None
    return command_line([str(o) for o in OmegaConf.load(path)])


def source_commit() -> str | None:
    """The git commit of this package's source checkout (None when it is not one, or git is missing)."""
    package = Path(__file__).resolve().parents[1]  # helsa_torchrl
    try:
        top = subprocess.run(
            ["git", "-C", str(package), "rev-parse", "--show-toplevel", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return None
    # an installed copy inside some other repository is not this package's checkout
    if len(top) != 2 or Path(top[0]).resolve() / "src" / package.name != package:
        return None
    return top[1]


def _write(path: Path, payload: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            torch.save(payload, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def load_checkpoint(
    path: str | os.PathLike,
    modules: Mapping[str, nn.Module],
    optimizers: Mapping[str, Optimizer],
    replay_buffers: Mapping[str, Any] | None = None,
    *,
    np_generator: np.random.Generator | None = None,
    restore_rng: bool = True,
    map_location: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Restore the named modules, optimizers and replay buffers (and the RNG states) from `path`.

    Only what is passed is restored (evaluation passes the policy and `optimizers={}`); each name must
    be in the checkpoint. Everything is checked first; on any mismatch a `ValueError` naming `path`
    lists the problems and nothing has been modified. Returns `counters`, `config` (plain dict or None),
    `extra`, and `created` / `torch_version`.
    """
    path = resolve_checkpoint(path)
    data = _read(path, map_location)
    problems: list[str] = []
    for name, module in modules.items():
        if name not in data["modules"]:
            problems.append(f"no module {name!r} (has {sorted(data['modules'])})")
        else:
            problems += _module_mismatch(name, module, data["modules"][name])
    for name, opt in optimizers.items():
        if name not in data["optimizers"]:
            problems.append(f"no optimizer {name!r} (has {sorted(data['optimizers'])})")
        else:
            problems += _optimizer_mismatch(name, opt, data["optimizers"][name])
    buffer_states = _buffer_states(data, replay_buffers or {}, map_location, problems)
    rng = data["rng"]
    if restore_rng:
        problems += _rng_problems(rng, np_generator)
    if problems:
        raise ValueError(f"checkpoint {path} does not fit:\n  " + "\n  ".join(problems))

    for name, module in modules.items():
        module.load_state_dict(data["modules"][name])
    for name, opt in optimizers.items():
        opt.load_state_dict(data["optimizers"][name])
    for name, rb in (replay_buffers or {}).items():
        rb.load_state_dict(buffer_states[name])
    if restore_rng:
        _set_rng_state(rng, np_generator)
    return {
        "counters": dict(data["counters"]),
        "config": _config(data),
        "extra": data["extra"],
        "created": data.get("created"),
        "torch_version": data.get("torch_version"),
        "command": data.get("command"),
        "git_commit": data.get("git_commit"),
    }


def _buffer_states(
    data: dict[str, Any], replay_buffers: Mapping[str, Any], map_location: Any, problems: list[str]
) -> dict[str, Any]:
    """The saved state of each of `replay_buffers` that fits its stored kind and capacity; what does
    not fit, or cannot be unpickled, is appended to `problems`."""
    states = {}
    for name, rb in replay_buffers.items():
        saved = data["replay_buffers"].get(name)
        if saved is None:
            problems.append(f"no replay buffer {name!r} (has {sorted(data['replay_buffers'])})")
            continue
        if saved["class"] != type(rb).__qualname__:
            problems.append(f"replay buffer {name!r} was a {saved['class']}, not a {type(rb).__qualname__}")
            continue
        if saved["capacity"] is not None and _capacity(rb) is not None and saved["capacity"] != _capacity(rb):
            problems.append(
                f"replay buffer {name!r} holds {saved['capacity']} items, this one {_capacity(rb)}"
            )
            continue
        try:
            states[name] = torch.load(
                io.BytesIO(saved["state"]), map_location=map_location, weights_only=False
            )
        except Exception as err:  # noqa: BLE001 - any unpickling failure means a corrupt blob
            problems.append(
                f"replay buffer {name!r} is unreadable ({type(err).__name__}: {_first_line(err)})"
            )
    return states


def _rng_problems(rng: dict[str, Any] | None, np_generator: np.random.Generator | None) -> list[str]:
    """Why the stored RNG states cannot be restored (with `np_generator`'s), or nothing."""
    if rng is None:
        return ["no RNG states (a policy file): load it with restore_rng=False"]
    if np_generator is None:
        return []
    saved = rng.get("np_generator")
    if saved is None:
        return ["no np.random.Generator state (none was passed to save_checkpoint)"]
    if saved["bit_generator"] != type(np_generator.bit_generator).__name__:
        return [
            f"np_generator is a {type(np_generator.bit_generator).__name__}, "
            f"the checkpoint's a {saved['bit_generator']}"
        ]
    return []


def checkpoint_info(path: str | os.PathLike) -> dict[str, Any]:
    """What a checkpoint holds, without restoring anything: counters, config, extra, the names of its
    modules, optimizers and replay buffers (e.g. to rebuild the networks from its config first), the
    provenance (``command``, ``git_commit``) and the file's size in bytes."""
    path = resolve_checkpoint(path)
    data = _read(path, "cpu")
    return {
        "counters": dict(data["counters"]),
        "config": _config(data),
        "extra": data["extra"],
        "modules": sorted(data["modules"]),
        "optimizers": sorted(data["optimizers"]),
        "replay_buffers": sorted(data["replay_buffers"]),
        "created": data.get("created"),
        "torch_version": data.get("torch_version"),
        "command": data.get("command"),
        "git_commit": data.get("git_commit"),
        "size_bytes": path.stat().st_size,
    }


# ------------------------------------------------------------------------------------------ reading
def _config(data: dict[str, Any]) -> dict[str, Any] | None:
    """The stored training config, an older file's keys renamed (`legacy.migrate_config`)."""
    return None if data["config"] is None else migrate_config(data["config"])


def _read(path: Path, map_location: str | torch.device) -> dict[str, Any]:
    if not path.is_file():
        raise ValueError(f"checkpoint {path}: no such file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - zip, pickle, EOF and runtime errors all mean "unreadable"
        raise ValueError(
            f"checkpoint {path} is unreadable (corrupt, truncated or not a torch file): "
            f"{type(err).__name__}: {_first_line(err)}"
        ) from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} is not a HELSA checkpoint (no format = {FORMAT!r} entry)")
    if data.get("version") != VERSION:
        raise ValueError(
            f"checkpoint {path} has format version {data.get('version')!r}; this code reads {VERSION}"
        )
    missing = [key for key in _REQUIRED if key not in data]
    if missing:
        raise ValueError(f"checkpoint {path} is incomplete: no {missing}")
    return data


def _module_mismatch(name: str, module: nn.Module, saved: Mapping[str, Any]) -> list[str]:
    current = module.state_dict()
    out = []
    missing = sorted(set(current) - set(saved))
    unexpected = sorted(set(saved) - set(current))
    if missing:
        out.append(f"module {name!r}: keys missing from the checkpoint: {missing[:8]}")
    if unexpected:
        out.append(f"module {name!r}: unexpected keys in the checkpoint: {unexpected[:8]}")
    for key in sorted(set(current) & set(saved)):
        have, got = current[key], saved[key]
        if not isinstance(have, torch.Tensor) or nn.parameter.is_lazy(have):
            continue
        if not isinstance(got, torch.Tensor) or got.shape != have.shape:
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            out.append(
                f"module {name!r}: {key} has shape {shape} in the checkpoint, {tuple(have.shape)} here"
            )
    return out


def _optimizer_mismatch(name: str, opt: Optimizer, saved: Mapping[str, Any]) -> list[str]:
    groups = saved.get("param_groups")
    if not isinstance(groups, list) or not isinstance(saved.get("state"), Mapping):
        return [f"optimizer {name!r}: not an optimizer state_dict"]
    if len(groups) != len(opt.param_groups):
        have = len(opt.param_groups)
        return [f"optimizer {name!r}: {len(groups)} parameter groups in the checkpoint, {have} here"]
    out = []
    for i, (group, have) in enumerate(zip(groups, opt.param_groups)):
        if len(group["params"]) != len(have["params"]):
            out.append(
                f"optimizer {name!r}: group {i} has {len(group['params'])} parameters in the checkpoint, "
                f"{len(have['params'])} here"
            )
    if out:
        return out
    params = {
        pid: p
        for group, have in zip(groups, opt.param_groups)
        for pid, p in zip(group["params"], have["params"])
    }
    for pid, state in saved["state"].items():
        param = params.get(pid)
        if param is None:
            out.append(f"optimizer {name!r}: state for unknown parameter id {pid}")
            continue
        if nn.parameter.is_lazy(param):
            continue
        for key, value in state.items():
            if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape != param.shape:
                out.append(
                    f"optimizer {name!r}: {key} of parameter {pid} has shape {tuple(value.shape)}, "
                    f"the parameter {tuple(param.shape)}"
                )
    return out


# -------------------------------------------------------------------------------------------- RNG
def _rng_state(np_generator: np.random.Generator | None) -> dict[str, Any]:
    kind, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)),
        "np_generator": _encode_numpy(np_generator.bit_generator.state) if np_generator is not None else None,
        "torch": torch.get_rng_state(),
        "cuda": None,
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: Mapping[str, Any], np_generator: np.random.Generator | None) -> None:
    random.setstate(state["python"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.cpu().numpy().astype(np.uint32), pos, has_gauss, cached))
    if np_generator is not None:
        np_generator.bit_generator.state = _decode_numpy(state["np_generator"])
    torch.set_rng_state(state["torch"].cpu())
    if state.get("cuda") is not None and torch.cuda.is_available():
        for device, cuda_state in enumerate(state["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state.cpu(), device)


def _encode_numpy(obj: Any) -> Any:
    """Bit-generator states hold numpy arrays and scalars, which weights_only loading refuses."""
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tobytes(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {key: _encode_numpy(value) for key, value in obj.items()}
    return obj


def _decode_numpy(obj: Any) -> Any:
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            return (
                np.frombuffer(obj["__ndarray__"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
            )
        return {key: _decode_numpy(value) for key, value in obj.items()}
    return obj


# ---------------------------------------------------------------------------------------- helpers
def _check_mapping(what: str, mapping: Mapping[str, Any], kind: type) -> None:
    for name, value in mapping.items():
        if not isinstance(name, str) or not isinstance(value, kind):
            raise TypeError(f"{what} must map str to {kind.__name__}, got {name!r}: {type(value).__name__}")


def _check_safe(obj: Any, where: str) -> None:
    if type(obj) in _SAFE_SCALARS or isinstance(obj, _SAFE_OBJECTS):
        return
    if type(obj) in (dict, OrderedDict):
        for key, value in obj.items():
            if not isinstance(key, (str, int)) or isinstance(key, bool):
                raise TypeError(f"{where}: key {key!r} must be a str or an int to be stored in a checkpoint")
            _check_safe(value, f"{where}[{key!r}]")
        return
    if type(obj) in (list, tuple, set, frozenset):
        for i, value in enumerate(obj):
            _check_safe(value, f"{where}[{i}]")
        return
    raise TypeError(
        f"{where} is a {type(obj).__module__}.{type(obj).__qualname__}, which a weights_only checkpoint "
        "cannot hold: store None, bool, int, float, str, bytes, tensors and containers of them"
    )


def _config_container(config: Any) -> Any:
    if config is None or isinstance(config, dict):
        return config
    from dataclasses import is_dataclass

    if isinstance(config, DictConfig):
        return OmegaConf.to_container(config, resolve=True)
    if is_dataclass(config):
        return OmegaConf.to_container(OmegaConf.structured(config), resolve=True)
    raise TypeError(f"config must be a DictConfig, a dataclass or a dict, got {type(config).__name__}")


def _capacity(rb: Any) -> int | None:
    size = getattr(getattr(rb, "_storage", None), "max_size", None)
    return int(size) if isinstance(size, numbers.Integral) else None


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0][:300] if text else ""


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where folders cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
