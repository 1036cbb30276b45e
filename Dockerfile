# One image for every VILTA service (router, editor, scheduler, learner, actors); docker-compose.yml
# picks the command. CPU torch: the learner can use a GPU only from an image built on a CUDA base.
#
#   docker build -t vilta:latest .                                   # python:3.11-slim, CPU torch index
#   docker build --build-arg BASE_IMAGE=my.registry/python:3.11-slim \
#                --build-arg TORCH_INDEX_URL= \
#                --build-arg PIP_FIND_LINKS=http://wheels.internal/ -t vilta:latest .
#
# Two stages: `deps` installs the pinned runtime dependencies (pyproject's `dependencies`, never the
# dev or test extras) into a venv and removes what the services never load; the runtime stage copies
# that venv and our sources onto a clean base and byte-compiles only what the services import.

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
# What the services never load: pip itself, torch's C++ headers, its test binaries and protoc (no
# compiler in this image builds extensions), the packages' own test suites, type stubs, torchrl's
# example scripts, TensorBoard's data server and gRPC (the learner only writes event files, which
# needs neither; TensorBoard is read on the host, from runs/), and all bytecode: pip compiled every
# module of every package (~190 MB), the runtime stage compiles the ones the services import.
# torch's libraries ship their full symbol tables (~90 MB): strip them (binutils only in this stage;
# where apt cannot reach a mirror the step says so and the libraries stay as they are). Only torch's:
# other wheels' libraries were rewritten by auditwheel/patchelf, which strip can corrupt.
RUN /opt/vilta/bin/pip uninstall -y -q tensorboard-data-server grpcio pip setuptools wheel 2>/dev/null; \
    cd /opt/vilta/lib/python3.11/site-packages \
    && rm -rf torch/include torch/test torch/bin/protoc* torch/bin/test_* torch/bin/*Test \
              benchmarks sota-check sota-implementations \
    && find . -type d \( -name tests -o -name __pycache__ \) -prune -exec rm -rf {} + \
    && find . -name '*.pyi' -delete \
    && if { command -v strip || { apt-get update -qq && apt-get install -y -qq --no-install-recommends binutils; }; } >/dev/null 2>&1; \
       then strip --strip-unneeded torch/lib/*.so*; \
       else echo "no binutils: torch's libraries are left unstripped"; fi

FROM ${BASE_IMAGE}
ENV PATH=/opt/vilta/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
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
# Bytecode for our packages, and for the modules of the venv and the base that the services import:
# importing each service's entry module (and what it imports only once running: the editor's app and
# uvicorn's protocols, the learner's TensorBoard writer) writes their bytecode: 3,283 of the venv's
# 7,537 modules, 90 MB of the 174 MB that pip would compile (without them a service imports ~3x
# slower). It is also the image's check that every service imports: a missing module fails the build.
# What else a service imports later compiles in memory as it loads. /tmp is left empty (HOME).
RUN mkdir -p /app/runs && python -m compileall -q proto actors learner editor_service services \
    && python -c "import proto, services.router, services.scheduler, editor_service.__main__, \
editor_service.app, learner.__main__, actors.__main__, torch.utils.tensorboard, httpx, \
uvicorn.loops.auto, uvicorn.protocols.http.auto, uvicorn.protocols.websockets.auto, uvicorn.lifespan.on" \
    && rm -rf /tmp/* /tmp/.[!.]*
# No bytecode written at run time: the services run as the owner of runs/, who cannot write /opt/vilta
# or /app, and a root one would only fill the container's own layer.
ENV PYTHONDONTWRITEBYTECODE=1
ENTRYPOINT ["python", "/app/deploy/entrypoint.py"]
# No CMD on purpose: every compose service sets its own command.
