# avatar-server daemon with its built-in default scene (the bundled recordings, looping).
#   docker build -f docker/Dockerfile -t avatar-server .
#   docker run --rm -p 8765:8765 avatar-server
# Mount a config to serve your own scene:
#   docker run --rm -p 8765:8765 -v $PWD/my.toml:/etc/avatar-server.toml:ro avatar-server \
#       serve --config /etc/avatar-server.toml --host 0.0.0.0
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY avatar_server ./avatar_server
COPY protocol ./protocol
COPY recordings ./recordings
RUN pip install . && useradd --system --no-create-home avatar
USER avatar
WORKDIR /tmp

EXPOSE 8765
# The container's network namespace is private: listen on all of its interfaces.
ENTRYPOINT ["avatar-server"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8765"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s \
    CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8765/healthz', timeout=2).status != 200)"
# docker stop sends SIGTERM: the daemon tells clients, closes recordings and exits 0.
STOPSIGNAL SIGTERM
