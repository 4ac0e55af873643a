# mgncs node image: one image, one container per ROS 2 node (see docker-compose.yml).
#
# No image registry is reachable from the build hosts, so nothing is pulled:
#   * the base is a local Debian 12 rootfs imported into Docker (docker/build-base.sh: debootstrap +
#     docker import, with python3.11, venv, cmake and a compiler already inside);
#   * Python packages come from a local wheelhouse (docker/make-wheelhouse.sh: pip download/wheel on a
#     host that can reach PyPI, once), installed with --no-index.
# Build from the repository root:
#   docker/build-image.sh            (stages the context: sources + wheelhouse, not the host .venv)
ARG BASE_IMAGE=mgncs/debian-bookworm:base
FROM ${BASE_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_INDEX=1 \
    PIP_FIND_LINKS=/wheelhouse \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MGNCS_WITH_ANDES=0 \
    MGNCS_PYTHON=python3.11

COPY docker/wheelhouse /wheelhouse
COPY requirements.txt requirements-andes.txt pyproject.toml /opt/mgncs/
COPY scripts /opt/mgncs/scripts
COPY ros_ws/src /opt/mgncs/ros_ws/src
COPY docker/entrypoint.sh /opt/mgncs/docker/entrypoint.sh
WORKDIR /opt/mgncs
# The project's own set-up (venv, pinned wheels, interface build with cmake, editable packages), offline.
RUN scripts/setup.sh && rm -rf build/setup ~/.cache

# Nodes talk over the container network (UDP): containers do not share /dev/shm, so Fast DDS's shared
# memory transport must not be used. Discovery: the default range (SUBNET) on the compose network.
ENV FASTDDS_BUILTIN_TRANSPORTS=UDPv4 \
    RMW_IMPLEMENTATION=rmw_fastrtps_cpp \
    ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET \
    ROS_LOG_DIR=/run/mgncs/ros_log \
    ROS_HOME=/run/mgncs/ros_home \
    MPLBACKEND=Agg
ENTRYPOINT ["/opt/mgncs/docker/entrypoint.sh"]
CMD ["mgncs", "--help"]
