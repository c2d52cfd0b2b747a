# The two set-up commands of the README: `make demo` runs the main job,
# `make test` runs the test suite. Both install missing system packages first.

.PHONY: setup demo test lint

setup:
	./scripts/setup-system.sh

# The main job on the embedded clip: forecasts.csv and rendered frames in demo_out/.
demo: setup
	cargo run --release -- demo

test: setup
	cargo test --all-targets

lint: setup
	cargo fmt --check
	cargo clippy --all-targets -- -D warnings
