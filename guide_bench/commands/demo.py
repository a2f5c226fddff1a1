"""``guide-bench demo``: placeholder until the chain's stages land (replaced below)."""
HELP = "the whole chain on the built-in synthetic dataset"
DESCRIPTION = HELP


def add_arguments(parser) -> None:
    parser.add_argument("--preset", default="mini")
    parser.add_argument("--out", default="guide-bench-demo")


def run(args) -> int:
    raise ValueError("demo: not wired yet")
