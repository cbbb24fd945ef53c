"""Imported by a zygote in a test: starts a thread at import time, so the zygote must refuse
to fork (a fork copies only the calling thread) and the starter must spawn instead."""

import threading

_stop = threading.Event()
threading.Thread(target=_stop.wait, daemon=True, name="import-time-thread").start()
