"""The configs that ship with platoon: where they are, what they are called, finding one by name.

In a checkout they are ``configs/`` beside the package; in an installed wheel they are package
data, ``platoon/configs/``.  A run config is any ``*.toml`` there; sweep specs live apart, in
``sweeps/``, and are never run configs.
"""

from __future__ import annotations

from pathlib import Path

from platoon.errors import ConfigError

__all__ = ["CONFIG_DIR", "shipped_configs", "resolve_config", "describe", "platoon_version"]


def _config_dir() -> Path:
    here = Path(__file__).resolve().parent
    installed = here / "configs"  # a wheel: package data
    return installed if installed.is_dir() else here.parent / "configs"  # a checkout


#: Where the shipped configs are.
CONFIG_DIR = _config_dir()


def shipped_configs() -> dict[str, Path]:
    """Every shipped run config, by name (its file name without ``.toml``), sorted."""
    return {p.stem: p for p in sorted(CONFIG_DIR.glob("*.toml"))}


def resolve_config(name_or_path: str | Path | None) -> Path:
    """The config file meant by ``name_or_path``.

    None is the shipped ``paper.toml``; an existing file is itself; anything else is looked up
    among the shipped configs by name (``paper``, ``long_chain``, or the same with ``.toml``).
    """
    if name_or_path is None:
        return CONFIG_DIR / "paper.toml"
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = shipped_configs()
    name = path.name[: -len(".toml")] if path.name.endswith(".toml") else path.name
    if path.parent == Path(".") and name in shipped:
        return shipped[name]
    if path.exists():
        return path  # a folder or something else: the reader says what is wrong with it
    raise ConfigError(
        f"{name_or_path}: cannot read config: no such file, and no shipped config of that name "
        f"(shipped: {', '.join(shipped)})"
    )


# fmt: skip


def describe(path: Path) -> str:
    """The first sentence of a config's leading comment (what it is for), or ''."""
    words: list[str] = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        text = line.lstrip("#").strip()
        # A sentence ends in a full stop before two spaces or at the end of a line (house style).
        head, stop, _ = text.partition(".  ")
        words.append(head + stop.strip())
        if stop or text.endswith("."):
            break
    return " ".join(w for w in words if w)


def platoon_version() -> str:
    """The installed platoon's version ("unknown" for a checkout on ``PYTHONPATH``)."""
    from importlib import metadata  # deferred: only provenance and sweeps ask

    try:
        return metadata.version("platoon") or "unknown"
    except metadata.PackageNotFoundError:
        return "unknown"
