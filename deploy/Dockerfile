# semmap's service (no training extras). Build from the repository root: docker build -f deploy/Dockerfile .
FROM python:3.11-slim
WORKDIR /opt/semmap
COPY pyproject.toml README.md alembic.ini ./
COPY app app
COPY engine engine
COPY models models
COPY migrations migrations
COPY frontend frontend
RUN pip install --no-cache-dir -e ".[postgres]"
EXPOSE 8000
CMD ["semmap", "serve", "--host", "0.0.0.0", "--port", "8000"]
