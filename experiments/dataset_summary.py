"""Print a dataset summary: python -m experiments.dataset_summary data/default [--json]."""
import json
import sys

from coil_jax.data import summary


def main(argv):
    args = [a for a in argv[1:] if not a.startswith("--")]
    s = summary.summarize(args[0] if args else "data/default")
    print(json.dumps(s, indent=1) if "--json" in argv else summary.format_summary(s))


if __name__ == "__main__":
    main(sys.argv)
