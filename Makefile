# The two set-up commands of the README: `make demo` runs the main job,
# `make test` runs the test suite. Both install missing system packages first.

.PHONY: setup demo test lint

setup:
	./scripts/setup-system.sh

# The main job. Until `dtp demo` (video -> forecasts) lands, it benchmarks
# the DTP ResNet-18 on generated weights on the default adapter.
demo: setup
	cargo run --release -- bench resnet18 --batch 1 --batch 8

test: setup
	cargo test --all-targets

lint: setup
	cargo fmt --check
	cargo clippy --all-targets -- -D warnings
