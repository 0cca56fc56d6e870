//! Policy runtime: ONNX policies with manifests behind the twin's `Controller` trait. No I/O.
