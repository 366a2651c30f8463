"""FMPy's FMU classes (FMU2Model, FMU2Slave, FMU3Model, FMU3Slave) with the C declarations of their FMI functions
made once per class and process, not once per instance.

FMPy's `_loadFunctions` declares each FMI function of a freshly loaded library (argtypes, restype, argnames) from
the annotations of the Python method of the same name: `inspect.getmembers` and `inspect.signature` of about 40
methods, 5-6 ms an instance. The declarations depend on the class alone. So the first instance of each class runs
FMPy's own `_loadFunctions`, and every later one gives its library's functions the declarations that run made.
"""
from __future__ import annotations

from typing import ClassVar

from fmpy.fmi2 import FMU2Model, FMU2Slave
from fmpy.fmi3 import FMU3Model, FMU3Slave

Declaration = tuple[list[str], list[type], object]   # (argnames, argtypes, restype) of one FMI function


class DeclaredOnce:
    """Mixin before an FMPy FMU class: `_loadFunctions` is FMPy's for the class's first instance, a copy of its
    declarations for the next (same functions, same ctypes types, looked up in this instance's library)."""

    declarations: ClassVar[dict[str, Declaration] | None] = None

    def _loadFunctions(self) -> None:
        declarations = type(self).declarations
        if declarations is None:
            super()._loadFunctions()
            type(self).declarations = {name: (f.argnames, f.argtypes, f.restype)
                                       for name, f in self._functions.items()}
            return
        for name, (argnames, argtypes, restype) in declarations.items():
            function = getattr(self.dll, name)  # AttributeError for a missing function, as in FMPy's loop
            function.argnames, function.argtypes, function.restype = argnames, argtypes, restype
            self._functions[name] = function


def declared_once(fmpy_class: type) -> type:
    """A subclass of `fmpy_class` with DeclaredOnce, under the same name (FMPy picks the FMI prefix by it)."""
    doc = f"FMPy's {fmpy_class.__name__}, its FMI functions declared once per process (DeclaredOnce)."
    return type(fmpy_class.__name__, (DeclaredOnce, fmpy_class), {"__module__": __name__, "__doc__": doc})


Declared2Model, Declared2Slave = declared_once(FMU2Model), declared_once(FMU2Slave)
Declared3Model, Declared3Slave = declared_once(FMU3Model), declared_once(FMU3Slave)
