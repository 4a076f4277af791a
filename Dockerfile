# One image for every project service; compose.yaml picks the service with
# `command:` and configures it with `environment:`.
#
#   docker build -t dual-expert-landing .
#   docker run --rm dual-expert-landing python -m services.fusion --help
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# CPU torch first, from PyTorch's own index: the PyPI wheel would pull CUDA.
# 2.13.0+cpu satisfies the project's torch==2.13.0 pin, so pip keeps it.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# The pinned dependencies in their own layer, so a code change does not
# reinstall them.
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# The project itself, weights/ included (the experts load weights/far.pt and
# weights/near.pt relative to /app).
COPY . .
RUN pip install --no-deps . \
    && useradd --create-home --uid 1000 app \
    && chown -R app:app /app

USER app

# compose.yaml names each service's command; run alone, the image runs the
# whole stack in one container (router on 127.0.0.1 inside it).
CMD ["python", "-m", "common.launch", "compose.yaml"]
