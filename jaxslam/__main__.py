"""``python -m jaxslam``: the command-line tool.

Interrupt handling starts before anything heavy is imported: Ctrl-C while JAX loads ends with
the same one line and exit status 130 as at any later point (SIGTERM: 143).
"""

import sys


def entry() -> int:
    from jaxslam import outputs

    outputs.safe_streams()
    with outputs.interrupt_handling():
        try:
            from jaxslam.cli import main

            return main()
        except KeyboardInterrupt as e:
            status = outputs.exit_status(e)
            outputs.report_interrupted(status)
            return status


if __name__ == "__main__":
    sys.exit(entry())
