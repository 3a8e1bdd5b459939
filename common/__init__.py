"""Types every layer shares: the error tree with its codes, the head pose, the recognition threshold.

This is the bottom of the import graph: ``gallery/``, ``service/`` and the SDK import it, and it imports
nothing of theirs and nothing numpy-heavy or web-related, so loading settings or the SDK never loads a
model runtime.
"""
