# The exotune image: the package with its PostgreSQL and Celery extras. No browser, no dev tools.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN useradd --create-home --uid 10001 exotune && mkdir -p /var/lib/exotune \
    && chown exotune /var/lib/exotune
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY backend ./backend
COPY frontend ./frontend
COPY migrations ./migrations
RUN pip install --no-cache-dir '.[postgres,celery]'
USER exotune
WORKDIR /var/lib/exotune
EXPOSE 8000
CMD ["exotune", "serve", "--host", "0.0.0.0"]
