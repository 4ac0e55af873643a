# mgncs node image: one image, one container per ROS 2 node (`mgncs run SCENARIO --containers`).
#
# No image registry is reachable from the build hosts, so nothing is pulled. Build it with `make image`
# (microgrid_graph/containers.py), which stages the context and passes:
#   * BASE_IMAGE: a local Debian 12 rootfs imported into Docker (debootstrap + docker import, with
#     python3.11, venv, cmake and a compiler inside);
#   * wheelhouse/: every pinned Python package as a wheel, installed with --no-index.
# Layers go from what changes least to what changes most: a change of the sources rebuilds only the last.
ARG BASE_IMAGE=mgncs/debian-bookworm:base
FROM ${BASE_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_INDEX=1 \
    PIP_FIND_LINKS=/wheelhouse \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MGNCS_WITH_ANDES=0 \
    MGNCS_PYTHON=python3.11

COPY wheelhouse /wheelhouse
COPY requirements.txt requirements-andes.txt pyproject.toml /opt/mgncs/
COPY scripts/setup.sh scripts/env.sh /opt/mgncs/scripts/
COPY ros_ws/src/microgrid_interfaces /opt/mgncs/ros_ws/src/microgrid_interfaces
WORKDIR /opt/mgncs
# The project's own set-up, offline: venv, pinned wheels, the interfaces built with cmake ...
RUN MGNCS_SETUP_SKIP_PACKAGES=1 scripts/setup.sh && rm -rf build ~/.cache
# ... then the sources and the editable packages (a few seconds).
COPY scripts /opt/mgncs/scripts
COPY ros_ws/src /opt/mgncs/ros_ws/src
COPY docker/entrypoint.sh /opt/mgncs/docker/entrypoint.sh
RUN scripts/setup.sh && rm -rf build ~/.cache

# Nodes talk over the container network (UDP): containers do not share /dev/shm, so Fast DDS's shared
# memory transport must not be used. The launcher passes the discovery settings of the run.
ENV FASTDDS_BUILTIN_TRANSPORTS=UDPv4 \
    RMW_IMPLEMENTATION=rmw_fastrtps_cpp \
    MPLBACKEND=Agg
ENTRYPOINT ["/opt/mgncs/docker/entrypoint.sh"]
CMD ["mgncs", "--help"]
