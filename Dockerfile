# bpc-rt in a container: the loopback default runs with no sound card (`make run`).
# A card: podman/docker run --device /dev/snd (ALSA), or a host's JACK server through
# its socket and shared memory (README, "In a container").
FROM python:3.11-slim-bookworm
WORKDIR /opt/bpc-rt
COPY tools/install-system-deps.sh tools/
RUN bash tools/install-system-deps.sh && rm -rf /var/lib/apt/lists/*
COPY . .
# what `make run` needs, not the test extras
RUN make .venv/bin/.installed-run
ENV PATH=/opt/bpc-rt/.venv/bin:$PATH
CMD ["make", "run"]
