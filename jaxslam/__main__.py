"""``python -m jaxslam``: the command-line tool.

Interrupt handling starts before anything heavy is imported: Ctrl-C while JAX loads ends with
the same one line and exit status 130 as at any later point (SIGTERM: 143).
"""

import sys


def entry() -> int:
    """The ``jaxslam`` command: :func:`jaxslam.cli.main` with signals handled."""
    from jaxslam import outputs

    def run() -> int:
        from jaxslam.cli import main

        return main()

    outputs.safe_streams()
    return outputs.run_interruptible(run)


if __name__ == "__main__":
    sys.exit(entry())
