# The two set-up commands of the README. Both work on a fresh Debian machine as root.
PY ?= python3

.PHONY: deps demo test test-fast

# System libraries: open3d needs libusb-1.0-0; the browser tests need Debian's chromium.
deps:
	apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null

# Install and start the main job on the built-in demo.
demo: deps
	$(PY) -m pip install -q -e .
	corepp-viewer

# Install everything (with the test extras and chromium) and run the whole test suite, slow and browser tests included.
test: deps
	apt-get install -y -qq chromium >/dev/null
	$(PY) -m pip install -q -e '.[test]'
	$(PY) -m pytest -q

# The quick loop while developing: no slow or browser tests.
test-fast:
	$(PY) -m pytest -q -m "not slow and not browser"
