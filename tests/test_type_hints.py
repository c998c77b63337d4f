"""Every public function and method of the core carries type hints (issue 17, item 6).

"Public" means module-level functions and methods of classes whose names do not start with `_`, defined
in a module under `diffphy_core/` (the function's `__module__` is that module). Each parameter but
self/cls/*args/**kwargs needs an annotation, and so does the return. Annotations are read without
evaluating them (`from __future__ import annotations` makes them strings, which is fine)."""
from __future__ import annotations

import importlib
import inspect
import pkgutil

import diffphy_core

#: modules not checked; keep this empty
EXEMPT_MODULES: set[str] = set()
#: single functions not checked ("module.qualname"); keep this empty
EXEMPT_FUNCTIONS: set[str] = set()

_SKIP_KINDS = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)


def _modules():
    yield diffphy_core
    for info in pkgutil.walk_packages(diffphy_core.__path__, prefix="diffphy_core."):
        yield importlib.import_module(info.name)


def _function(obj):
    """The Python function behind obj (a jax.jit or functools.wraps wrapper unwrapped), else None."""
    if not inspect.isfunction(obj) and callable(obj) and hasattr(obj, "__wrapped__"):
        obj = inspect.unwrap(obj)
    return obj if inspect.isfunction(obj) else None


def _public_functions(module):
    """(qualname, function) for the public functions and public methods of public classes of `module`."""
    for name, obj in vars(module).items():
        if name.startswith("_"):
            continue
        fn = _function(obj)
        if fn is not None and fn.__module__ == module.__name__:
            yield name, fn
        elif inspect.isclass(obj) and obj.__module__ == module.__name__:
            for mname, member in vars(obj).items():
                if mname.startswith("_"):
                    continue
                if isinstance(member, (staticmethod, classmethod)):
                    member = member.__func__
                elif isinstance(member, property):
                    member = member.fget
                member = _function(member)
                if member is not None and member.__module__ == module.__name__:
                    yield f"{name}.{mname}", member


def _missing_hints(fn) -> list[str]:
    sig = inspect.signature(fn, eval_str=False)
    missing = []
    for i, (pname, param) in enumerate(sig.parameters.items()):
        if param.kind in _SKIP_KINDS:
            continue
        if i == 0 and pname in ("self", "cls"):
            continue
        if param.annotation is inspect.Parameter.empty:
            missing.append(pname)
    if sig.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


def test_public_functions_have_type_hints():
    problems = []
    checked = 0
    for module in _modules():
        if module.__name__ in EXEMPT_MODULES:
            continue
        for qualname, fn in _public_functions(module):
            key = f"{module.__name__}.{qualname}"
            if key in EXEMPT_FUNCTIONS:
                continue
            checked += 1
            missing = _missing_hints(fn)
            if missing:
                problems.append(f"{key}: {', '.join(missing)}")
    assert checked > 100, f"only {checked} public functions found: is the walk broken?"
    assert not problems, "public functions without type hints:\n" + "\n".join(problems)
