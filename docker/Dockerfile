# modarm's image, the conventional way (needs a registry for the rust image):
# build one static binary, ship it alone in an empty image.
# docker/Dockerfile.scratch is the same runtime stage for a prebuilt binary.

ARG RUST_IMAGE=rust:1.89-bookworm

FROM ${RUST_IMAGE} AS build
# The console's browser app is built with npm by upper-hmi's build script.
RUN apt-get update && apt-get install -y --no-install-recommends nodejs npm \
 && rm -rf /var/lib/apt/lists/* && mkdir /data-empty
WORKDIR /src
COPY . .
# Static glibc: the binary needs no libraries, so the runtime image can be
# empty; it resolves compose service names through /etc/hosts and DNS.
RUN host="$(rustc -vV | sed -n 's/^host: //p')" \
 && RUSTFLAGS='-C target-feature=+crt-static' \
    CARGO_PROFILE_RELEASE_DEBUG=0 CARGO_PROFILE_RELEASE_STRIP=symbols \
    cargo build --release --locked --target "$host" -p modarm \
 && cp "target/$host/release/modarm" /modarm \
 && /modarm --version

FROM scratch
COPY --from=build /modarm /modarm
# The console's data directory, owned by the user the services run as, so
# that a named volume mounted there starts out writable for it.
COPY --from=build --chown=65534:65534 /data-empty /data
# No root: nothing in the image but /data is writable and the services need no privilege
# (Docker lets unprivileged processes bind ports below 1024 in a container).
USER 65534:65534
EXPOSE 8080 7100 7101 502 7201 7300 47000/udp
ENTRYPOINT ["/modarm"]
CMD ["--help"]
