# One image for every VILTA service (router, editor, scheduler, learner, actors); docker-compose.yml
# picks the command. CPU torch: the learner can use a GPU only from an image built on a CUDA base.
#
#   docker build -t vilta:latest .                                   # python:3.11-slim, CPU torch index
#   docker build --build-arg BASE_IMAGE=my.registry/python:3.11-slim \
#                --build-arg TORCH_INDEX_URL= \
#                --build-arg PIP_FIND_LINKS=http://wheels.internal/ -t vilta:latest .
#
# Two stages: `deps` installs the pinned dependencies into a venv (pip, its caches and the build-only
# parts of the wheels stay there); the runtime stage copies that venv and our sources onto a clean base.

# A Python 3.11 image (Debian or slim), the same in both stages: the venv links to its interpreter.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS deps
# Where torch comes from. Empty = the default index (on Linux that is a multi-GB CUDA build, unless a
# find-links location offers the +cpu wheel, which pip then prefers as the higher local version).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Extra wheel locations (space-separated URLs or paths), e.g. a local wheel mirror. pip reads the
# variable itself; being an ARG of this stage, it never reaches the runtime image.
ARG PIP_FIND_LINKS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN python3 -m venv /opt/vilta
# torch first, in its own layer: the large, rarely changing part.
RUN /opt/vilta/bin/pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0
# The other pinned dependencies, read from pyproject.toml (our own packages are copied as sources
# below, so a code change rebuilds neither of these layers).
COPY pyproject.toml /tmp/pyproject.toml
RUN /opt/vilta/bin/python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" >/tmp/requirements.txt \
    && /opt/vilta/bin/pip install -r /tmp/requirements.txt
# What the services never run: pip itself, torch's C++ headers, its test binaries and protoc (no
# compiler in this image builds extensions), and the packages' own test suites. torch's libraries
# ship their full symbol tables (~90 MB): strip them (binutils only in this stage; where apt cannot
# reach a mirror the step says so and the libraries stay as they are). Only torch's: other wheels'
# libraries were rewritten by auditwheel/patchelf, which strip can corrupt.
RUN /opt/vilta/bin/pip uninstall -y -q pip setuptools wheel 2>/dev/null; \
    cd /opt/vilta/lib/python3.11/site-packages \
    && rm -rf torch/include torch/test torch/bin/protoc* torch/bin/test_* torch/bin/*Test \
    && find . -type d -name tests -prune -exec rm -rf {} + \
    && if { command -v strip || { apt-get update -qq && apt-get install -y -qq --no-install-recommends binutils; }; } >/dev/null 2>&1; \
       then strip --strip-unneeded torch/lib/*.so*; \
       else echo "no binutils: torch's libraries are left unstripped"; fi

FROM ${BASE_IMAGE}
ENV PATH=/opt/vilta/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HOME=/tmp
COPY --from=deps /opt/vilta /opt/vilta
WORKDIR /app
# Only what the services run (.dockerignore keeps tests, benchmarks, .env, .venv and runs/ out).
COPY proto proto
COPY actors actors
COPY learner learner
COPY editor_service editor_service
COPY services services
COPY configs configs
COPY deploy deploy
# runs/ is where the learner and the editor write: a bind mount in compose, owned by whoever runs
# the stack. The entrypoint starts as root only to hand runs/ to that user, then drops to it.
RUN mkdir -p /app/runs && python -m compileall -q proto actors learner editor_service services
ENTRYPOINT ["python", "/app/deploy/entrypoint.py"]
# No CMD on purpose: every compose service sets its own command.
