//! Cutting an ONNX graph to one input and some outputs: a sparse scene's file holds two independent graphs
//! (image -> keypoint scores and descriptor map; descriptors -> scene coordinates), and each backend builds one
//! plan per half. Pure functions on the protobuf structs.

use std::collections::HashSet;

use tract_onnx::pb::{GraphProto, ModelProto};

use crate::Error;

/// `proto` with only `input` as graph input, only `outputs` (in this order) as graph outputs, and only the
/// nodes and initializers those outputs need. Fails when an output is not produced or when the kept nodes read
/// another graph input.
pub fn cut(proto: &ModelProto, input: &str, outputs: &[&str]) -> Result<ModelProto, Error> {
    let invalid = |message: String| Error::InvalidModel(message);
    let graph = proto.graph.as_ref().ok_or_else(|| invalid("the model has no graph".into()))?;
    let initializers: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let graph_inputs: HashSet<&str> = graph.input.iter().map(|v| v.name.as_str()).collect();
    if !graph_inputs.contains(input) {
        return Err(invalid(format!("the graph has no input {input:?}")));
    }
    // A control-flow node's subgraphs may read outer values that its inputs do not list; the walk below could
    // not see them, so such graphs are refused (the trainer exports none).
    let has_subgraph =
        |n: &&tract_onnx::pb::NodeProto| n.attribute.iter().any(|a| a.g.is_some() || !a.graphs.is_empty());
    if let Some(node) = graph.node.iter().find(has_subgraph) {
        return Err(invalid(format!(
            "node {:?} ({}) has subgraphs; such a graph cannot be cut",
            node.name, node.op_type
        )));
    }
    // Walk back from the outputs: a node is kept when it produces a needed value.
    let mut needed: HashSet<String> = outputs.iter().map(|s| (*s).to_owned()).collect();
    let mut keep = vec![false; graph.node.len()];
    for (index, node) in graph.node.iter().enumerate().rev() {
        if node.output.iter().any(|o| needed.contains(o)) {
            keep[index] = true;
            needed.extend(node.input.iter().filter(|i| !i.is_empty()).cloned());
        }
    }
    let produced: HashSet<&str> = graph
        .node
        .iter()
        .zip(&keep)
        .filter(|(_, kept)| **kept)
        .flat_map(|(node, _)| node.output.iter().map(String::as_str))
        .collect();
    for output in outputs {
        if !produced.contains(output) && *output != input {
            return Err(invalid(format!("no node produces output {output:?}")));
        }
    }
    for name in &needed {
        let name = name.as_str();
        if !produced.contains(name)
            && !initializers.contains(name)
            && name != input
            && graph_inputs.contains(name)
        {
            return Err(invalid(format!(
                "the outputs {outputs:?} also need graph input {name:?}, not only {input:?}"
            )));
        }
    }
    // Built field by field: cloning the whole graph would copy every weight first.
    let mut graph_out = GraphProto {
        name: graph.name.clone(),
        doc_string: graph.doc_string.clone(),
        node: graph.node.iter().zip(&keep).filter(|(_, k)| **k).map(|(n, _)| n.clone()).collect(),
        initializer: graph.initializer.iter().filter(|t| needed.contains(&t.name)).cloned().collect(),
        input: graph.input.iter().filter(|v| v.name == input).cloned().collect(),
        value_info: graph.value_info.clone(),
        ..GraphProto::default()
    };
    graph_out.output = Vec::with_capacity(outputs.len());
    for output in outputs {
        let value = graph
            .output
            .iter()
            .find(|v| v.name == *output)
            .ok_or_else(|| invalid(format!("{output:?} is not a graph output")))?;
        graph_out.output.push(value.clone());
    }
    graph_out.value_info.retain(|v| needed.contains(&v.name) || produced.contains(v.name.as_str()));
    Ok(ModelProto { graph: Some(graph_out), ..proto.clone() })
}

#[cfg(test)]
mod tests {
    use tract_onnx::pb::{NodeProto, TensorProto, ValueInfoProto};

    use super::*;

    fn value(name: &str) -> ValueInfoProto {
        ValueInfoProto { name: name.into(), ..ValueInfoProto::default() }
    }

    fn node(op: &str, inputs: &[&str], output: &str) -> NodeProto {
        NodeProto {
            op_type: op.into(),
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: vec![output.into()],
            ..NodeProto::default()
        }
    }

    /// Two independent halves, as in a sparse scene: image -> (scores, features); descriptors -> coords.
    fn two_halves() -> ModelProto {
        let graph = GraphProto {
            node: vec![
                node("Relu", &["image"], "trunk"),
                node("Neg", &["trunk"], "scores"),
                node("Abs", &["trunk"], "features"),
                node("MatMul", &["descriptors", "w"], "coords"),
            ],
            initializer: vec![TensorProto { name: "w".into(), ..TensorProto::default() }],
            input: vec![value("image"), value("descriptors")],
            output: vec![value("scores"), value("features"), value("coords")],
            ..GraphProto::default()
        };
        ModelProto { graph: Some(graph), ..ModelProto::default() }
    }

    fn names(values: &[ValueInfoProto]) -> Vec<&str> {
        values.iter().map(|v| v.name.as_str()).collect()
    }

    #[test]
    fn keeps_only_what_the_outputs_need() {
        let proto = two_halves();
        let image = cut(&proto, "image", &["features", "scores"]).expect("image half");
        let graph = image.graph.as_ref().expect("graph");
        assert_eq!(names(&graph.input), ["image"]);
        assert_eq!(names(&graph.output), ["features", "scores"], "outputs in the order asked");
        assert_eq!(graph.node.iter().map(|n| n.op_type.as_str()).collect::<Vec<_>>(), ["Relu", "Neg", "Abs"]);
        assert!(graph.initializer.is_empty());
        let head = cut(&proto, "descriptors", &["coords"]).expect("head half");
        let graph = head.graph.as_ref().expect("graph");
        assert_eq!((graph.node.len(), graph.initializer.len()), (1, 1));
    }

    #[test]
    fn refuses_outputs_that_need_another_input_or_do_not_exist() {
        let proto = two_halves();
        let error = cut(&proto, "image", &["coords"]).expect_err("coords need descriptors");
        assert!(error.to_string().contains("descriptors"), "{error}");
        let error = cut(&proto, "image", &["nothing"]).expect_err("no such output");
        assert!(error.to_string().contains("nothing"), "{error}");
        let error = cut(&proto, "pixels", &["scores"]).expect_err("no such input");
        assert_eq!(error.code(), "invalid_model");
    }
}
