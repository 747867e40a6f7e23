import atexit
import os
import sys

from .cli import main

code = main(sys.argv[1:])
bpy = sys.modules.get("bpy")
if bpy is not None and bpy.app.version < (5, 0, 0):
    # The bpy 4.5 module deadlocks in a C++ static destructor at interpreter exit once it has
    # rendered (a GlobalState condition variable, seen with gdb in bpy 4.5.17): run Python's own
    # exit handlers, flush, and leave without the C++ teardown.
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code or 0)
sys.exit(code)
