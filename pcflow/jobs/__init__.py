"""The jobs behind the command line: collect/convert, evaluate, ablate, demo, and the CLI wiring itself.

Each job reads its options from one config dataclass; ``cli``
turns them into ``pcflow`` subcommands. This is the only layer that imports
``viz``.
"""
