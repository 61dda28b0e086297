# teleop daemon image. The control PC needs host networking to reach the arms and the tracking
# service, and an rtprio limit so the servo threads may run at real-time priority:
# docker run --network host --ulimit rtprio=20 -v /etc/teleop:/etc/teleop teleop
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY teleop ./teleop
RUN pip install --no-cache-dir . \
    && groupadd --gid 10001 teleop \
    && useradd --create-home --uid 10001 --gid 10001 teleop \
    && mkdir -p /var/lib/teleop/sessions \
    && chown -R teleop:teleop /var/lib/teleop

COPY settings.toml /etc/teleop/settings.toml
USER 10001:10001
WORKDIR /var/lib/teleop
CMD ["teleop", "run", "--config", "/etc/teleop/settings.toml"]
