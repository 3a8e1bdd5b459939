"""Evaluation of recognition policies over multi-view datasets described by a ``manifest.csv``.

``activeface eval`` (:mod:`.cli`) runs it. The pieces, in the order a run uses them:

* :mod:`.protocols` — which images are enrolled and which are queries (by ``yaw_deg``/tilt/series only);
* :mod:`.analysis` — per-image vision (detection, embedding, pose, synthesized views), cached on disk;
* :mod:`.runner` — in-memory gallery, the cached frame scorer, episodes of every policy, the oracle;
* :mod:`.remote` — the same episodes through the HTTP API with the SDK (``--url``);
* :mod:`.metrics` — accuracy, oracle, gap closure and move statistics (pure);
* :mod:`.report` and :mod:`.plots` — JSON, markdown and PNG output.

Nothing is imported here, so ``activeface`` commands other than ``eval`` do not load this machinery.
"""
