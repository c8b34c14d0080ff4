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
import dataclasses
import difflib
import fnmatch
import importlib
import inspect
import os
import pkgutil
import sys
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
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
    "ROLE_ALIASES",
    "PluginImportError",
    "role_of",
    "find",
    "arguments",
    "add_search_dirs",
    "import_plugin",
    "import_modules",
    "import_submodules",
    "to_plain",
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
        cfg = to_plain(cfg)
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


def to_plain(cfg: Any) -> Any:
    """OmegaConf containers -> plain dict/list, anything else unchanged."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf  # here: `uq4r --help` loads the registry, not yaml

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


ROLE_ALIASES: dict[str, str] = {  # what ``uq4r list ROLE`` also accepts for a role
    **{reg.kind: key for key, reg in ALL_REGISTRIES.items()},
    **{key.rstrip("s"): key for key in ALL_REGISTRIES},
    "flow_param": "flow_params",
    "flowparams": "flow_params",
    "position embeddings": "positions",
    "loss_terms": "losses",
    "loss": "losses",
}


def role_of(word: str) -> str | None:
    """The ``ALL_REGISTRIES`` key a role word names ("heads", "head", "flow_param", ...), or None."""
    w = word.strip().lower().replace("-", "_")
    if w in ALL_REGISTRIES:
        return w
    return ROLE_ALIASES.get(w)


def find(name: str) -> builtins.list[tuple[str, RegistryEntry]]:
    """Every (role key, entry) registered as ``name`` (or a former name of it), over all roles."""
    found = []
    for key, reg in ALL_REGISTRIES.items():
        if name in reg:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                found.append((key, reg.entry(name)))
    return found


def arguments(obj: Callable[..., Any]) -> dict[str, Any]:
    """Constructor arguments -> their defaults (``inspect.Parameter.empty`` marks a required one); ``**kw`` as "**"."""
    out: dict[str, Any] = {}
    for p in inspect.signature(obj).parameters.values():
        if p.name == "self":
            continue
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            out[f"**{p.name}"] = inspect.Parameter.empty
        elif p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY):
            out[p.name] = p.default
    return out


class PluginImportError(ImportError, ValueError):
    """A plugin module (YAML ``imports:``, ``--imports``, an entry point) cannot be imported; one line, exit code 2.

    A ValueError as well, so the command line reports it as a user error (``uq4r.errors.USER_ERRORS``).
    """


_SEARCH_DIRS: builtins.list[str] = []  # folders added for ``imports:`` (the YAML files' own folders)


def add_search_dirs(dirs: Iterable[str | os.PathLike[str]]) -> builtins.list[str]:
    """Put folders on the import path, after everything already there, and on PYTHONPATH for child processes.

    The folders of the YAML files whose ``imports:`` are loaded: a plugin file beside its config
    imports without setting PYTHONPATH, in this process and in the processes it starts (sweep
    workers, DDP ranks). Returns the folders added by this call.
    """
    added = []
    for d in dirs:
        folder = str(Path(d).resolve())
        if folder not in sys.path:
            sys.path.append(folder)
            added.append(folder)
        if folder not in _SEARCH_DIRS:
            _SEARCH_DIRS.append(folder)
        env = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        if folder not in env:
            os.environ["PYTHONPATH"] = os.pathsep.join([*env, folder])
    return added


def _searched() -> str:
    """The folders an import searches, for an error message: cwd, PYTHONPATH and the YAML folders first."""
    env = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    first = [os.getcwd(), *env, *_SEARCH_DIRS]
    shown = list(dict.fromkeys(first))
    rest = len([p for p in sys.path if p and p not in shown])
    return ", ".join(shown) + (f" (+ {rest} site folders)" if rest else "")


def _where_it_failed(err: BaseException) -> str:
    """'file:line' of the innermost traceback frame of ``err`` (the plugin's own line), or ''."""
    tb = err.__traceback__
    last = None
    while tb is not None:
        last = tb
        tb = tb.tb_next
    return f" at {last.tb_frame.f_code.co_filename}:{last.tb_lineno}" if last is not None else ""


def import_plugin(mod: str, source: str = "imports:") -> Any:
    """Import one plugin module -> the module; PluginImportError (one line: module, where searched, the fix)."""
    try:
        return importlib.import_module(mod)
    except ModuleNotFoundError as err:
        missing = err.name or ""
        if missing and (mod == missing or mod.startswith(missing + ".")):
            stem = mod.replace(".", "/")
            where = "beside the YAML file" if "imports:" in source else "in the current folder"
            raise PluginImportError(
                f"cannot import plugin module '{mod}' (listed in {source}): no {stem}.py or {stem}/ in the "
                f"folders searched: {_searched()}; put {stem}.py {where}, or set "
                f"PYTHONPATH=<the folder that holds it> (or pip install the package that provides it)"
            ) from err
        raise PluginImportError(
            f"plugin module '{mod}' (listed in {source}) was found but failed to import{_where_it_failed(err)}: "
            f"it needs the module '{missing}', which is not installed (pip install it, or set PYTHONPATH)"
        ) from err
    except PluginImportError:
        raise
    except Exception as err:  # an error inside the plugin's own code: name the line
        msg = " ".join(str(err.args[0] if isinstance(err, KeyError) and err.args else err).split())
        raise PluginImportError(
            f"plugin module '{mod}' (listed in {source}) failed to import{_where_it_failed(err)}: "
            f"{type(err).__name__}: {msg}"
        ) from err


def import_submodules(package_name: str, package_path: list[str]) -> list[str]:
    """Import all non-private modules below ``package_name`` so their decorators register; returns their names."""
    names = []
    for info in pkgutil.iter_modules(package_path):
        if info.name.startswith("_"):
            continue
        importlib.import_module(f"{package_name}.{info.name}")
        names.append(info.name)
    return names


def import_modules(
    modules: Iterable[str], search: Iterable[str | os.PathLike[str]] = (), source: str = "imports:"
) -> builtins.list[Any]:
    """Import third-party modules (YAML ``imports:``) so their decorators register; ``search``: extra folders.

    ``search`` (the YAML file's folder) is appended to the import path first. A module that
    cannot be found, or fails inside, raises PluginImportError naming it, the folders searched and the fix.
    """
    add_search_dirs(search)
    return [import_plugin(str(mod), source) for mod in modules]


_ENTRY_POINTS_LOADED = False


def load_entry_point_plugins(group: str = "uq4r.plugins") -> builtins.list[str]:
    """Import every module advertised in the ``uq4r.plugins`` entry-point group (once) -> their entry names."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return []
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points  # here: `uq4r --help` loads the registry, not importlib.metadata

    loaded = []
    for ep in entry_points(group=group):
        dist = getattr(ep, "dist", None)
        who = f"the '{group}' entry point '{ep.name}'" + (f" of the package {dist.name}" if dist is not None else "")
        try:
            ep.load()
        except PluginImportError:
            raise
        except ModuleNotFoundError as err:
            raise PluginImportError(
                f"{who} names the module '{ep.value}', which cannot be imported ({err}); reinstall that package "
                f"(pip install -e .) or remove the entry point"
            ) from err
        except Exception as err:
            raise PluginImportError(
                f"{who} ({ep.value}) failed to import{_where_it_failed(err)}: {type(err).__name__}: {err}"
            ) from err
        loaded.append(ep.name)
    return loaded


def _shapes(x: Any) -> Any:
    """Tensors -> their shapes (tuples), through dicts, lists, tuples and dataclasses; other values as repr."""
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        return tuple(int(d) for d in x.shape)
    if isinstance(x, Mapping):
        return {str(k): _shapes(v) for k, v in x.items()}
    if isinstance(x, (builtins.list, tuple)):
        return [_shapes(v) for v in x]
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _shapes(getattr(x, f.name)) for f in dataclasses.fields(x) if getattr(x, f.name) is not None}
    return repr(x)


def _declared(shape: Any) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ")" if isinstance(shape, (tuple, builtins.list)) else str(shape)


def describe(name: str, role: str | None = None) -> dict[str, Any]:
    """One component's card -> {role, name, module, doc, arguments {arg: default | "<required>"}, inputs, outputs}.

    Built from its smallest test config (``test_config``): ``inputs`` / ``outputs`` are the
    declared ones (a head's ``provides()``, a loss's ``requirements()`` and batch keys, a
    flow parameterization's channels, a metric's outputs and direction) and, for modules with
    ``example_inputs()``, the shapes of one example call. KeyError names the roles and close names.
    """
    hits = find(name)
    if role is not None:
        key = role_of(role) or role
        hits = [(k, e) for k, e in hits if k == key]
    if not hits:
        known = sorted({n for reg in ALL_REGISTRIES.values() for n in reg._entries})
        close = difflib.get_close_matches(name, known, n=3)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise KeyError(f"no registered component named '{name}'{hint} (`uq4r list` shows every name)")
    if len(hits) > 1 and role is None:
        raise KeyError(f"'{name}' is registered in several roles ({[k for k, _ in hits]}); pass --role ROLE")
    key, entry = hits[0]
    reg = ALL_REGISTRIES[key]
    args = {k: ("<required>" if v is inspect.Parameter.empty else v) for k, v in arguments(entry.obj).items()}
    card: dict[str, Any] = {
        "role": key,
        "name": entry.name,
        "module": f"{getattr(entry.obj, '__module__', '?')}.{getattr(entry.obj, '__qualname__', '?')}",
        "doc": " ".join((inspect.getdoc(entry.obj) or "").split("\n\n")[0].split()),
        "arguments": args,
        "test_config": reg.test_config(entry.name),
        "aliases": sorted(old for old, new in reg.aliases().items() if new == entry.name),
        "inputs": {},
        "outputs": {},
    }
    try:
        obj = reg.build(reg.test_config(entry.name))
    except Exception as err:  # a card without the built parts is still useful; say why
        card["note"] = f"not built from its test config: {type(err).__name__}: {' '.join(str(err).split())}"
        return card
    _fill_io(card, key, obj)
    return card


def _fill_io(card: dict[str, Any], key: str, obj: Any) -> None:
    """Declared (and example) inputs / outputs of a built component into ``card``."""
    ins, outs = card["inputs"], card["outputs"]
    if key == "losses":
        for r in obj.requirements():
            ins[r.where()] = f"{_declared(r.shape)}, from head '{r.head}' ({r.config})"
        for b in getattr(obj, "requires_batch", ()):
            ins[f"batch['{b}']"] = "batch key"
        outs["LossValue"] = "per_sample (B,), available (B,), logs"
        return
    if key == "metrics":
        for r in getattr(obj, "requires", ()):
            ins[f"out['{r}']"] = "model output on the frame-0 track queries, folded to (T, N, ...)"
        for c in getattr(obj, "requires_clip", ()):
            ins[f"clip['{c}']"] = "evaluation clip key"
        outs[card["name"]] = "higher is better" if getattr(obj, "higher_is_better", None) else "lower is better"
        return
    if key == "datasets":
        try:
            outs.update({f"sample['{k}']": v for k, v in _shapes(obj[0]).items()})
        except Exception as err:
            card["note"] = f"its first sample fails: {type(err).__name__}: {err}"
        return
    if key == "flow_params":
        ins["raw"] = f"(..., {obj.num_channels})"
    if key == "heads" and type(obj).__name__ != "CameraHead" and "dim" in card["arguments"]:
        ins["features"] = (
            "(B, Q, dim): what its node's `input:` names (uq4r.contracts.HeadInput; qc by default); the model fills in dim"
        )
    if hasattr(obj, "provides"):
        try:
            outs.update({k: _declared(v) for k, v in obj.provides().items()})
        except NotImplementedError:
            pass
    if hasattr(obj, "example_inputs"):
        try:
            import torch  # here, not at the top: the registry stays stdlib-only so `uq4r --help` skips torch

            example = obj.example_inputs()
            ins["example call"] = _shapes(list(example))
            with torch.no_grad():
                got = obj(*example)
            outs["example returns"] = _shapes(got)
        except Exception as err:
            card["note"] = f"its example call fails: {type(err).__name__}: {' '.join(str(err).split())}"
