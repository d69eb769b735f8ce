"""``python -m jaxcmsd.paper._worker FD``: the second process of `jaxcmsd reproduce`
(see `jaxcmsd.paper._chains`)."""

import sys

from jaxcmsd.paper._chains import worker_main

if __name__ == "__main__":
    worker_main(int(sys.argv[1]))
