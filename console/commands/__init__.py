"""One module per `stitch` command (or benchmark); each defines ``register(add)``.

``add(group, name, help)`` returns an ``argparse.ArgumentParser`` for ``stitch NAME`` (group
``None``) or ``stitch GROUP NAME`` (group ``"bench"``, ``"train"``, ``"log"``); the module
sets ``parser.set_defaults(func=...)`` where ``func(args) -> int`` is the exit code.
Modules import their heavy dependencies inside ``func`` so that ``stitch --help`` is fast.
"""
