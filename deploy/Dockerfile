# Ground-station side of powersvc: `powersvc listen` and a Python Zenoh router (`powersvc listen -m router`).
# Build from the repository root:   docker build -f deploy/Dockerfile -t powersvc .
FROM python:3.11-slim

# eclipse-zenoh, pymavlink, numpy and scipy ship manylinux wheels: no compiler needed.
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1 RUST_LOG=warn
WORKDIR /opt/powersvc
COPY pyproject.toml README.md ./
COPY powersvc ./powersvc
COPY sim ./sim
RUN pip install . && useradd --system --home /opt/powersvc powersvc
COPY deploy/zenoh /etc/powersvc/zenoh
USER powersvc
# Zenoh router ports (tcp and the TLS example)
EXPOSE 7447/tcp 7448/tcp
ENTRYPOINT ["powersvc"]
CMD ["listen", "--help"]
