"""Hooks of the live schemathesis CLI run (``SCHEMATHESIS_HOOKS=tests.hardening.schemathesis_hooks``).

Registered globally, as the CLI loads them; the in-process fuzz test registers the same hook on its own
schema instead, so importing this module from a test would change every other schema of the process.
"""

from __future__ import annotations

import schemathesis

from tests.hardening.real_faces import examples_with_real_faces, with_real_faces

schemathesis.hook("map_case")(with_real_faces)
schemathesis.hook("before_add_examples")(examples_with_real_faces)
