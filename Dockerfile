# teleop daemon image (docs/deployment.md). Build: docker build -t teleop .
# Run on the control PC, on the host's network (the arms and the tracking service), with an
# RLIMIT_RTPRIO so the non-root daemon may put its threads on SCHED_FIFO:
#   docker run -d --name teleop --network host --ulimit rtprio=20 --restart on-failure:5 \
#     -v /run/teleop:/run/teleop \
#     -v teleop-sessions:/var/lib/teleop/sessions \
#     -v teleop-calibration:/var/lib/teleop/calibration \
#     -v /etc/teleop/settings.toml:/etc/teleop/settings.toml:ro teleop
# (the host's /run/teleop owned by uid 10001: packaging/teleop-docker.tmpfiles.conf makes it.)
# (--cap-add SYS_NICE would not do it: a non-root process gets no added capability in its
# effective set, as Docker sets no ambient ones, and this image runs as the user teleop.)
#
# Base image: the official python:3.11-slim-bookworm (Python 3.11.17, Debian 12), pinned to its
# multi-platform OCI index digest as published by the Docker Official Images in
# github.com/docker-library/repo-info, repos/python/remote/3.11-slim-bookworm.md (commit
# 1080259f82617f4d7f86ac8f537f69a8564daa05, image built 2026-10-06); the same digest is pinned
# by several public Dockerfiles. It was not pulled from here: `docker buildx imagetools inspect
# python:3.11-slim-bookworm` shows the current one when it is time to move the pin.
FROM python:3.11-slim-bookworm@sha256:0a310eeecf4e1f5a0743f9a6520c90c88d089c903ca5fd283f501e3a805f5f89 AS base

# -- build: a venv from the hash-pinned lock, then the project itself without dependencies ----
FROM base AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
RUN python -m venv /opt/teleop/.venv
COPY requirements.lock ./
# Every wheel is checked against its sha256 in the lock; the lock also pins the build backend
# (setuptools, wheel), so the project below builds with nothing fetched unpinned.
RUN /opt/teleop/.venv/bin/pip install --require-hashes --only-binary=:all: -r requirements.lock
COPY pyproject.toml README.md ./
COPY teleop ./teleop
RUN /opt/teleop/.venv/bin/pip install --no-deps --no-build-isolation . \
    && /opt/teleop/.venv/bin/pip check

# -- runtime ------------------------------------------------------------------------------
FROM base
LABEL org.opencontainers.image.title="teleop" \
      org.opencontainers.image.description="Real-time dual-arm teleoperation daemon: Leap Motion hands to two UR arms over RTDE" \
      org.opencontainers.image.licenses="Apache-2.0"
ENV PATH=/opt/teleop/.venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
# The user teleop (uid/gid 10001): give host operators this gid as a group to let them use the
# control socket through the mounted /run/teleop (docs/deployment.md).
RUN groupadd --system --gid 10001 teleop \
    && useradd --system --uid 10001 --gid teleop --home-dir /var/lib/teleop \
        --no-create-home --shell /usr/sbin/nologin teleop \
    && install -d -o teleop -g teleop -m 0750 /var/lib/teleop /var/lib/teleop/sessions \
        /var/lib/teleop/calibration /run/teleop
COPY --from=build /opt/teleop/.venv /opt/teleop/.venv
# The container's settings: the control socket, sessions and calibration at the paths below.
# Mount your own over it (keep its [control] socket); `teleop check-config` validates one.
COPY packaging/container-settings.toml /etc/teleop/settings.toml
USER 10001:10001
WORKDIR /var/lib/teleop
# Sessions (MCAP recordings) and the per-arm calibration outlive the container.
VOLUME ["/var/lib/teleop/sessions", "/var/lib/teleop/calibration"]
# The control socket /run/teleop/teleop.sock: mount the host's /run/teleop here to run
# `teleop halt|resume|reset|status` from the host; `docker exec teleop teleop status` always works.
# healthy = the daemon answers on its control socket (`teleop status` exits 0; 1 if it does not).
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["teleop", "status", "--config", "/etc/teleop/settings.toml"]
STOPSIGNAL SIGTERM
# --start-halted: after a fault and a restart (--restart on-failure) the daemon comes up
# latched in HALT, and nothing moves until an operator's `teleop resume`.
CMD ["teleop", "run", "--start-halted", "--config", "/etc/teleop/settings.toml"]
