# Two entry points for a fresh machine: `make test` and `make serve`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# The CPU wheel of torch that this machine kind carries; install it before the
# package so that its `torch>=2.1,<3` requirement installs nothing more.
TORCH_PIN ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: install test test-all serve protos clean

# The light client (clients/python, import rice_client) goes in first: the package requires rice-client.
$(STAMP): pyproject.toml clients/python/pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_PIN)
	$(PIP) install -q -e ./clients/python
	$(PIP) install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(PY) -m pytest -q

serve: $(STAMP)
	$(VENV)/bin/rice serve

protos: $(STAMP)
	$(PY) -m service.protogen

clean:
	rm -rf $(VENV) build dist *.egg-info

# --- system packages for the browser tests (/ui, /docs), the C++ client (examples/cpp) and the ROS bridge (clients/ros)
# Debian's packages, installed as root (or through sudo) only when dpkg does not list them all already;
# the package lists are refreshed only when an install from the present ones fails. SYSTEM_DEPS=0 skips
# this (the tests that need them then skip).
BROWSER_DEBS := chromium chromium-driver
CPP_DEBS := cmake g++ make pkg-config libgrpc++-dev libprotobuf-dev protobuf-compiler protobuf-compiler-grpc \
	nlohmann-json3-dev
# ROS 1 (Noetic-era, Debian's own build) for clients/ros and tests/test_ros.py; roslaunch for its launch file
ROS_DEBS := python3-rospy python3-rosmaster python3-sensor-msgs python3-message-filters python3-rostopic \
	python3-roslaunch
SYSTEM_DEPS ?= 1
APT := DEBIAN_FRONTEND=noninteractive apt-get -y -qq -o Dpkg::Use-Pty=0 -o Dpkg::Options::=--force-unsafe-io
CPP_BUILD ?= build/cpp

define apt_install
	@missing=$$(for p in $(1); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q ' installed$$' || echo $$p; done); \
	missing=$$(echo $$missing); \
	if [ "$(SYSTEM_DEPS)" = 0 ] || [ -z "$$missing" ]; then exit 0; fi; \
	if ! command -v apt-get >/dev/null; then echo "$@: no apt-get; install $$missing yourself (their tests skip)"; exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then sudo=; elif command -v sudo >/dev/null; then sudo="sudo -n"; \
	else echo "$@: not root and no sudo; install $$missing as root (their tests skip)"; exit 0; fi; \
	echo "$@: apt-get install $$missing"; start=$$(date +%s); \
	$$sudo env $(APT) install --no-install-recommends $$missing >/dev/null 2>&1 || \
	  { $$sudo env $(APT) update >/dev/null && $$sudo env $(APT) install --no-install-recommends $$missing >/dev/null; } && \
	echo "$@: installed in $$(( $$(date +%s) - start )) s"
endef

.PHONY: system-deps browser-deps cpp-deps ros-deps ros cpp-client viewer-screenshot

system-deps:  ## all the sets below, with one apt-get run
	$(call apt_install,$(BROWSER_DEBS) $(CPP_DEBS) $(ROS_DEBS))

browser-deps:  ## chromium + chromedriver for tests/test_ui_browser.py
	$(call apt_install,$(BROWSER_DEBS))

cpp-deps:  ## CMake, g++, gRPC C++ and protobuf for examples/cpp
	$(call apt_install,$(CPP_DEBS))

ros-deps:  ## rospy, rosmaster, sensor_msgs, message_filters, rostopic, roslaunch for clients/ros (Debian's ROS 1)
	$(call apt_install,$(ROS_DEBS))

ros: $(STAMP) ros-deps  ## the ROS node's package (clients/ros, import rice_ros) into $(VENV); ROS comes from Debian
	$(PIP) install -q --no-deps -e ./clients/ros

test test-all: system-deps

cpp-client: cpp-deps  ## build examples/cpp into $(CPP_BUILD)/rice_client
	cmake -S examples/cpp -B $(CPP_BUILD) -DCMAKE_BUILD_TYPE=Release
	cmake --build $(CPP_BUILD) --parallel

viewer-screenshot: $(STAMP) browser-deps  ## docs/viewer.png: the viewer after refining the demo frame
	RICE_UI_SCREENSHOT=docs/viewer.png $(PY) -m pytest -q tests/test_ui_browser.py -k refines_the_demo_frame

# --- the CPU image, built and run by a test (deploy/image_test.py; README "Docker"). Docker when a
# daemon answers, else podman from Debian (with runc; debootstrap makes the base image where no
# registry answers). Not part of `make test`: it takes minutes (see the README).
IMAGE_DEBS := podman runc debootstrap

.PHONY: image-deps image-test

image-deps:  ## podman, runc and debootstrap for image-test
	$(call apt_install,$(IMAGE_DEBS))

image-test: $(STAMP)  ## build the CPU image, run it, send the demo frame through REST and gRPC, SIGTERM it
	@if ! timeout 20 docker info >/dev/null 2>&1; then $(MAKE) --no-print-directory image-deps; fi
	$(PY) deploy/image_test.py
