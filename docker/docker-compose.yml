# One container per node of the mgncs ROS 2 graph, on a user-defined bridge network.
#
#   docker/build-base.sh && docker/make-wheelhouse.sh && docker build -f docker/Dockerfile -t mgncs/node .
#   mgncs run restoration --out docker/run --prepare-only       # run_config.json (read by every node)
#   docker-compose -f docker/docker-compose.yml up --abort-on-container-exit
#   mgncs run restoration --out docker/run --summarise          # summary.json and plots on the host
#
# MGNCS_RUN_DIR (default ./run, next to this file) is mounted at /run/mgncs in every container: the run
# configuration is read from it and every node writes its results into it. Realtime mode shares the
# host's clock (containers use the host kernel's clock). Validate with: docker-compose -f ... config -q
version: "3.8"

x-node: &node
  image: ${MGNCS_IMAGE:-mgncs/node:latest}
  networks: [mgncs]
  volumes:
    - ${MGNCS_RUN_DIR:-./run}:/run/mgncs
  environment: &env
    ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-42}
    RMW_IMPLEMENTATION: rmw_fastrtps_cpp
    ROS_AUTOMATIC_DISCOVERY_RANGE: SUBNET
    FASTDDS_BUILTIN_TRANSPORTS: UDPv4
    ROS_LOG_DIR: /run/mgncs/ros_log
    PYTHONUNBUFFERED: "1"
  init: true
  stop_signal: SIGINT
  stop_grace_period: 20s

services:
  recorder:
    <<: *node
    command: [python, -m, analysis.nodes.recorder_node, --ros-args, -p, "output:=/run/mgncs/run.mcap"]

  cyber_link:
    <<: *node
    command: [python, -m, controllers.nodes.cyber_link_node, --ros-args, -r, "__node:=cyber_link",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]

  mgc:
    <<: *node
    command: [python, -m, controllers.nodes.mgc_node, --ros-args, -r, "__node:=mgc",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]

  pcc_reporter:
    <<: *node
    command: [python, -m, controllers.nodes.reporter_node, --ros-args, -r, "__node:=pcc_reporter",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]

  lc_g1:
    <<: *node
    command: [python, -m, controllers.nodes.lc_node, --ros-args, -r, "__node:=lc_G1", -p, "generator:=G1",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]

  lc_g2:
    <<: *node
    command: [python, -m, controllers.nodes.lc_node, --ros-args, -r, "__node:=lc_G2", -p, "generator:=G2",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]

  lc_g3:
    <<: *node
    command: [python, -m, controllers.nodes.lc_node, --ros-args, -r, "__node:=lc_G3", -p, "generator:=G3",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]

  plant:
    <<: *node
    # the time master: clock and rate from run_config.json (mgncs run --clock/--rate --prepare-only)
    command: [python, -m, sim_plant.nodes.plant_node, --ros-args, -r, "__node:=plant",
              -p, "config:=/run/mgncs/run_config.json", -p, "output_dir:=/run/mgncs"]
    depends_on: [recorder, cyber_link, mgc, pcc_reporter, lc_g1, lc_g2, lc_g3]

networks:
  mgncs:
    driver: bridge
