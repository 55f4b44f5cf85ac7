"""Placeholder for the `stage_node` console script (implemented in a later issue)."""
import sys


def main(argv=None):
    print('stage_node: not implemented yet (issue 5)', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
