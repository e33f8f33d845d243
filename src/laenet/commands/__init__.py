"""One module per ``laenet`` command, each with ``register(subparsers)``."""
