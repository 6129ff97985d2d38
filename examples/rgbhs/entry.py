"""How the scripts of ``examples/`` end: the exit status of ``main()``, and a usage error printed as
``<script>: error: ...`` with status 2 instead of a traceback."""

from __future__ import annotations

import sys
from collections.abc import Callable


def run_script(
    main: Callable[[], int], prog: str, errors: tuple[type[BaseException], ...] = (ValueError, OSError)
) -> None:
    """Exit with ``main()``'s status; one of ``errors`` is printed as ``prog: error: ...`` and exits with 2."""
    try:
        sys.exit(main())
    except errors as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        sys.exit(2)
