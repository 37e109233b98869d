# bpc-rt in a container: the loopback default runs with no sound card.
FROM python:3.11-slim-bookworm
WORKDIR /opt/bpc-rt
COPY tools/install-system-deps.sh tools/
RUN bash tools/install-system-deps.sh && rm -rf /var/lib/apt/lists/*
COPY . .
RUN make .venv/bin/.installed-test
ENV PATH=/opt/bpc-rt/.venv/bin:$PATH
CMD ["make", "run"]
