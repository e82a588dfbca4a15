# dms-ray on the Ray 2.61 GPU image (CUDA, Python 3.11). Build from the repository root:
#   docker build -f deploy/Dockerfile -t dms-ray:0.1.0 .
# The image carries the code and the bundled tiny generator; SD2 weights and datasets are mounted
# (see deploy/kuberay/rayjob-generate.yaml), never baked in.
FROM rayproject/ray:2.61.0-py311-gpu

WORKDIR /home/ray/dms-ray
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users dms_ray ./dms_ray
COPY --chown=ray:users jobs ./jobs
COPY --chown=ray:users conf ./conf

# torch from the CUDA index that matches the base image; the rest from PyPI. Ray is already in
# the base image at the pinned version, so pip keeps it.
# mlflow[auth]: the basic-auth app of deploy/mlflow/mlflow-server.yaml (Flask-WTF).
RUN pip install --no-cache-dir "torch>=2.4,<3" \
 && pip install --no-cache-dir -e . "mlflow[auth]>=3,<4" \
 && python -c "import dms_ray, diffusers, mlflow, flask_wtf; print('dms-ray image ok')"

ENV HF_HUB_OFFLINE=1 \
    DMS_RUNS_DIR=/mnt/runs
