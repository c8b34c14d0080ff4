"""One flat registry per extension point (one per role), plus plugin discovery.

A component registers by name with a decorator and is built from a config node
``{name: <registered name>, **kwargs}``. Typos fail early: an unknown name lists the
registered names and the closest match, an unknown kwarg lists the accepted arguments, and
a name registered in another role ("'pixel_shuffle_pyramid' is a pyramid, not a fusion")
says so. A renamed component keeps its old name as an alias (``register(..., aliases=[...])``
or ``REG.alias(old, new)``), so configs and checkpoints that store the old name still build;
building by an alias emits a DeprecationWarning naming the new name.

The decoder side has one registry per role: ``PYRAMIDS`` (backbone tokens -> feature
levels), ``FUSIONS`` (sampled levels -> q_s), ``DECODERS`` (q_s x M_t -> q_c), ``POSITIONS``
(uv -> embedding), ``REFINERS`` (q_c -> refined q_c) and ``MATCHERS`` (q_c -> q_c plus an
explicit match in the target view).
"""

from __future__ import annotations

import builtins
import difflib
import fnmatch
import importlib
import inspect
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Registry",
    "RegistryEntry",
    "BACKBONES",
    "PYRAMIDS",
    "FUSIONS",
    "DECODERS",
    "POSITIONS",
    "REFINERS",
    "MATCHERS",
    "HEADS",
    "FLOW_PARAMS",
    "LOSSES",
    "DATASETS",
    "METRICS",
    "ALL_REGISTRIES",
    "import_modules",
    "load_entry_point_plugins",
]


@dataclass
class RegistryEntry:
    """A registered component: the constructor and its smallest test config."""

    name: str
    obj: Callable[..., Any]
    test_config: dict[str, Any] = field(default_factory=dict)
    description: str = ""


class Registry:
    """Name -> constructor map with decorator registration and checked ``build``."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, RegistryEntry] = {}
        self._aliases: dict[str, str] = {}  # old name -> current name
        _ROLES.append(self)

    # -- registration -------------------------------------------------------------
    def register(
        self,
        name: str | None = None,
        *,
        test_config: Mapping[str, Any] | None = None,
        override: bool = False,
        aliases: Iterable[str] = (),
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: register a class or factory under ``name`` (default: its __name__).

        ``test_config`` holds the kwargs of the smallest instance that the generic
        conformance tests build and run; ``aliases`` are former names that keep building it.
        """

        def deco(obj: Callable[..., Any]) -> Callable[..., Any]:
            key = name or obj.__name__
            if key in self._entries and not override and not _same_definition(self._entries[key].obj, obj):
                raise KeyError(f"{self.kind} '{key}' is already registered (by {self._entries[key].obj!r})")
            doc = (inspect.getdoc(obj) or "").strip().splitlines()
            self._entries[key] = RegistryEntry(key, obj, dict(test_config or {}), doc[0] if doc else "")
            for old in aliases:
                self.alias(old, key)
            return obj

        return deco

    def alias(self, old: str, new: str) -> None:
        """Keep the former name ``old`` building the component now registered as ``new``."""
        if old in self._entries:
            raise KeyError(f"{self.kind} alias '{old}' would hide the registered {self.kind} '{old}'")
        if old in self._aliases and self._aliases[old] != new:
            raise KeyError(f"{self.kind} alias '{old}' already points to '{self._aliases[old]}'")
        self._aliases[old] = new

    def aliases(self) -> dict[str, str]:
        """A copy of the alias table: former name -> current name."""
        return dict(self._aliases)

    def resolve(self, name: str) -> str:
        """The current registered name for ``name`` (itself, or the target of an alias, with a DeprecationWarning)."""
        seen = []
        while name in self._aliases and name not in self._entries:
            seen.append(name)
            name = self._aliases[name]
            if name in seen:
                raise KeyError(f"{self.kind} alias cycle: {' -> '.join(seen + [name])}")
        if seen:
            warnings.warn(
                f"{self.kind} '{seen[0]}' was renamed to '{name}'; the old name still builds but may "
                f"be removed, update the config",
                DeprecationWarning,
                stacklevel=3,
            )
        return name

    # -- lookup -------------------------------------------------------------------
    def __contains__(self, name: str) -> bool:
        return name in self._entries or name in self._aliases

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self):
        return iter(sorted(self._entries))

    def list(self, pattern: str = "*") -> list[str]:
        """Registered names matching a glob ``pattern``, sorted."""
        return sorted(n for n in self._entries if fnmatch.fnmatch(n, pattern))

    def entry(self, name: str) -> RegistryEntry:
        """The entry for ``name`` (aliases resolved); unknown names raise KeyError naming the role or the closest match."""
        name = self.resolve(name)
        if name not in self._entries:
            for other in _ROLES:
                if other is not self and name in other._entries:
                    raise KeyError(
                        f"'{name}' is a {other.kind}, not a {self.kind}; registered {self.kind} names: {self.list()}"
                    )
            close = difflib.get_close_matches(str(name), list(self._entries), n=1, cutoff=0.0)
            hint = f" Did you mean '{close[0]}'?" if close else ""
            raise KeyError(f"Unknown {self.kind} '{name}'.{hint} Registered {self.kind} names: {self.list()}")
        return self._entries[name]

    def get(self, name: str) -> Callable[..., Any]:
        """The constructor registered as ``name`` (or a former name of it)."""
        return self.entry(name).obj

    def test_config(self, name: str) -> dict[str, Any]:
        """A copy of the smallest test config of ``name`` (including ``name``)."""
        entry = self.entry(name)
        return {"name": entry.name, **entry.test_config}

    def accepted_kwargs(self, name: str) -> builtins.list[str] | None:  # `list` here is Registry.list
        """Keyword arguments the constructor accepts; None when it takes ``**kwargs``."""
        fn = self.get(name)
        sig = inspect.signature(fn)
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()):
            return None
        return [
            p.name
            for p in sig.parameters.values()
            if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY) and p.name != "self"
        ]

    def check_kwargs(self, name: str, kwargs: Iterable[str]) -> None:
        """Raise TypeError naming the component when a kwarg is not accepted."""
        accepted = self.accepted_kwargs(name)
        if accepted is None:
            return
        bad = [k for k in kwargs if k not in accepted]
        if bad:
            hints = []
            for k in bad:
                close = difflib.get_close_matches(k, accepted, n=1)
                hints.append(f"'{k}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
            raise TypeError(
                f"{self.kind} '{name}' got unknown argument(s) {', '.join(hints)}; accepted arguments: {accepted}"
            )

    def build(self, cfg: Mapping[str, Any] | str, **extra: Any) -> Any:
        """Build from ``{name: ..., **kwargs}`` (or a bare name); ``extra`` fills in kwargs."""
        if isinstance(cfg, str):
            cfg = {"name": cfg}
        cfg = _to_plain(cfg)
        if not isinstance(cfg, dict) or "name" not in cfg:
            raise KeyError(f"A {self.kind} config needs a 'name' key, got {cfg!r}")
        cfg = dict(cfg)
        entry = self.entry(cfg.pop("name"))
        kwargs = {**extra, **cfg}
        self.check_kwargs(entry.name, kwargs)
        return entry.obj(**kwargs)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.list()})"


def _same_definition(a: Any, b: Any) -> bool:
    """Same object, or the same module-level definition imported again (a plugin module reloaded from ``imports:``)."""
    if a is b:
        return True
    qa, qb = getattr(a, "__qualname__", ""), getattr(b, "__qualname__", "")
    if "<" in qa:  # lambdas and local definitions are never re-imports
        return False
    return (getattr(a, "__module__", None), qa) == (getattr(b, "__module__", None), qb)


def _to_plain(cfg: Any) -> Any:
    """OmegaConf containers -> plain dict/list, anything else unchanged."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(cfg, (DictConfig, ListConfig)):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    return cfg


_ROLES: list[Registry] = []  # every registry, so a name used in the wrong role can say where it belongs

BACKBONES = Registry("backbone")
PYRAMIDS = Registry("pyramid")
FUSIONS = Registry("fusion")
DECODERS = Registry("decoder")  # the query decoder role (q_s x M_t -> q_c); the name is kept for plugins
POSITIONS = Registry("position embedding")
REFINERS = Registry("refiner")
MATCHERS = Registry("matcher")
HEADS = Registry("head")
FLOW_PARAMS = Registry("flow_param")
LOSSES = Registry("loss")
DATASETS = Registry("dataset")
METRICS = Registry("metric")

ALL_REGISTRIES: dict[str, Registry] = {
    "backbones": BACKBONES,
    "pyramids": PYRAMIDS,
    "fusions": FUSIONS,
    "decoders": DECODERS,
    "positions": POSITIONS,
    "refiners": REFINERS,
    "matchers": MATCHERS,
    "heads": HEADS,
    "flow_params": FLOW_PARAMS,
    "losses": LOSSES,
    "datasets": DATASETS,
    "metrics": METRICS,
}


def import_modules(modules: Iterable[str]) -> None:
    """Import third-party modules (YAML ``imports:``) so their decorators register."""
    for mod in modules:
        try:
            importlib.import_module(mod)
        except ImportError as err:
            raise ImportError(f"Could not import plugin module '{mod}' listed in 'imports': {err}") from err


_ENTRY_POINTS_LOADED = False


def load_entry_point_plugins(group: str = "uq4r.plugins") -> list[str]:
    """Import every module advertised in the ``uq4r.plugins`` entry-point group (once)."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return []
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points

    loaded = []
    for ep in entry_points(group=group):
        ep.load()
        loaded.append(ep.name)
    return loaded
