# One image for every zenpref role; the command picks the role.
#   docker build -f deploy/Dockerfile -t zenpref .
FROM python:3.11-slim
ENV MUJOCO_GL=disabled PYTHONUNBUFFERED=1
WORKDIR /opt/zenpref
COPY requirements/ci.txt requirements/ci.txt
# The pinned set; on a machine without the local CPU wheel, take torch's CPU index.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r requirements/ci.txt
COPY . .
RUN pip install --no-cache-dir --no-deps .
ENTRYPOINT ["zenpref"]
