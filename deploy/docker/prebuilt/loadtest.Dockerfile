# abp-loadtest runtime image from the binary already built on the host (`make images`, scripts/images.sh).
# The build context is a temporary directory holding only `abp-loadtest`. BASE as in server.Dockerfile here.
ARG BASE=debian:bookworm-slim
FROM ${BASE} AS runtime
ARG VERSION=0.0.0
ARG REVISION=unknown
LABEL org.opencontainers.image.title="abp-loadtest" \
      org.opencontainers.image.description="ABPolicy load generator: many mock robots against policy servers" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${REVISION}" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 abp \
 && useradd --system --uid 10001 --gid abp --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin abp \
 && install -d -o 10001 -g 10001 -m 0750 /var/lib/abp
COPY abp-loadtest /usr/local/bin/abp-loadtest
ENV RUST_LOG=info
USER 10001:10001
WORKDIR /var/lib/abp
HEALTHCHECK NONE
ENTRYPOINT ["/usr/local/bin/abp-loadtest"]
CMD ["--help"]
