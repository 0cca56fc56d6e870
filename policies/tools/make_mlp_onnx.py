#!/usr/bin/env python3
"""Writes small ONNX models for the policy runtime's tests and benchmarks.

Needs `numpy` and `onnx` (pip, into the project's .venv). Three kinds:

  mlp    obs [1, N] -> Gemm/Elu hidden layers -> actions [1, M], seeded random weights.
         The full-size ExBody2 student for benchmarks (not committed):
           make_mlp_onnx.py mlp --input 819 --hidden 1024 1024 512 --output 23 /tmp/student_full.onnx
  ratio  actions = (x0 * 1) / (x0 * 1) for every joint: NaN when obs[0] == 0 (0/0), else 1.
         The runtime's NaN-fallback test drives it with the observation.
  const  actions = obs * 0 + bias: fixed actions (e.g. out of the clip range).

Every model has a fixed input shape [1, N]; `--meta key=value` adds ONNX metadata_props.
"""

import argparse

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 13
IR_VERSION = 8


def tensor(name, array):
    return numpy_helper.from_array(np.asarray(array, dtype=np.float32), name)


def mlp(args, rng):
    dims = [args.input, *args.hidden, args.output]
    nodes, inits = [], []
    x = args.input_name
    for i, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:])):
        w = rng.standard_normal((fan_out, fan_in)) * np.sqrt(2.0 / fan_in) * args.weight_gain
        b = rng.standard_normal(fan_out) * 0.01
        inits += [tensor(f"w{i}", w), tensor(f"b{i}", b)]
        last = i == len(dims) - 2
        y = args.output_name if last else f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, f"w{i}", f"b{i}"], [y], transB=1))
        if not last:
            nodes.append(helper.make_node("Elu", [y], [f"a{i}"], alpha=1.0))
            y = f"a{i}"
        x = y
    return nodes, inits


def ratio(args, _rng):
    a = np.zeros((args.input, args.output))
    a[0, :] = 1.0
    nodes = [
        helper.make_node("MatMul", [args.input_name, "a"], ["y"]),
        helper.make_node("Div", ["y", "y"], [args.output_name]),
    ]
    return nodes, [tensor("a", a)]


def const(args, _rng):
    bias = np.array([float(v) for v in args.bias.split(",")]) if args.bias else np.zeros(args.output)
    if bias.size == 1:
        bias = np.full(args.output, bias[0])
    if bias.size != args.output:
        raise SystemExit(f"--bias has {bias.size} values, --output is {args.output}")
    nodes = [
        helper.make_node("MatMul", [args.input_name, "zero"], ["y"]),
        helper.make_node("Add", ["y", "bias"], [args.output_name]),
    ]
    return nodes, [tensor("zero", np.zeros((args.input, args.output))), tensor("bias", bias[None, :])]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=["mlp", "ratio", "const"])
    p.add_argument("out", help="path of the .onnx to write")
    p.add_argument("--input", type=int, required=True, help="observation size N")
    p.add_argument("--output", type=int, required=True, help="action size M")
    p.add_argument("--hidden", type=int, nargs="*", default=[], help="hidden layer sizes (mlp)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weight-gain", type=float, default=1.0)
    p.add_argument("--bias", default="", help="const: comma-separated action values (1 or M)")
    p.add_argument("--input-name", default="obs")
    p.add_argument("--output-name", default="actions")
    p.add_argument("--meta", action="append", default=[], help="metadata_props entry key=value")
    args = p.parse_args()

    rng = np.random.default_rng(args.seed)
    nodes, inits = {"mlp": mlp, "ratio": ratio, "const": const}[args.kind](args, rng)
    graph = helper.make_graph(
        nodes,
        f"exbody_test_{args.kind}",
        [helper.make_tensor_value_info(args.input_name, TensorProto.FLOAT, [1, args.input])],
        [helper.make_tensor_value_info(args.output_name, TensorProto.FLOAT, [1, args.output])],
        inits,
    )
    model = helper.make_model(graph, producer_name="exbody make_mlp_onnx.py", opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    for kv in args.meta:
        key, _, value = kv.partition("=")
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model)
    onnx.save(model, args.out)


if __name__ == "__main__":
    main()
