"""Temporary changes to Blender data, undone in reverse order on exit.

Export instruments materials, adds view layers and moves objects; none of it may outlive
the export, so that the user's open scene (and the .blend) stays exactly as it was.
"""

from __future__ import annotations

from contextlib import AbstractContextManager


class Scratch(AbstractContextManager):
    def __init__(self):
        self._undo: list = []

    def set(self, owner, attribute: str, value) -> None:
        """owner.attribute = value, remembering the old value: a copy of a value type (mathutils' vectors, colours
        and matrices, which read live), the very data-block or struct it pointed at otherwise (an ID's copy() would
        add a duplicate to the file and put it in the user's scene)."""
        old = getattr(owner, attribute)
        if hasattr(old, "copy") and not hasattr(old, "as_pointer") and not isinstance(old, (str, bytes)):
            try:
                old = old.copy()
            except TypeError:
                pass
        self._undo.append(lambda: setattr(owner, attribute, old))
        setattr(owner, attribute, value)

    def set_item(self, owner, key: str, value) -> None:
        """owner[key] = value for ID custom properties, deleting or restoring afterwards."""
        had = key in owner.keys()
        old = owner[key] if had else None

        def undo():
            if had:
                owner[key] = old
            elif key in owner.keys():
                del owner[key]

        self._undo.append(undo)
        owner[key] = value

    def on_exit(self, callback) -> None:
        self._undo.append(callback)

    def restore(self) -> None:
        while self._undo:
            self._undo.pop()()

    def __exit__(self, *exc):
        self.restore()
        return False
