//! Checking a candidate checkpoint against the model being served, from its config and its safetensors headers
//! alone (nothing is loaded): the request shapes robots depend on, the architecture, and every tensor's name and
//! shape, in whichever tensor-name layout the checkpoint uses.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Read;
use std::path::Path;

use super::CheckpointFiles;
use crate::model::manifest::expected_tensors;
use crate::model::{CheckpointConfig, TensorPrefixes};

/// Tensor names and shapes of one safetensors file, from its header; checks that the file holds all the data
/// the header promises (a truncated file fails here). A header over `max_header_bytes` is refused before it is
/// read.
pub fn safetensors_shapes(path: &Path, max_header_bytes: u64) -> Result<BTreeMap<String, Vec<usize>>, String> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut file = std::fs::File::open(path).map_err(|e| format!("{name}: {e}"))?;
    let len = file.metadata().map_err(|e| format!("{name}: {e}"))?.len();
    let mut n = [0u8; 8];
    file.read_exact(&mut n).map_err(|_| format!("{name} is truncated: {len} bytes, not even a safetensors header"))?;
    let n = u64::from_le_bytes(n);
    if n > max_header_bytes {
        return Err(format!(
            "{name}: its safetensors header declares {n} bytes; a checkpoint of this shape needs at most \
             {max_header_bytes}"
        ));
    }
    if 8 + n > len {
        return Err(format!("{name} is truncated or not safetensors: a {n}-byte header in a {len}-byte file"));
    }
    let mut header = vec![0u8; n as usize];
    file.read_exact(&mut header).map_err(|e| format!("{name}: reading its header: {e}"))?;
    #[derive(serde::Deserialize)]
    struct Info {
        shape: Vec<usize>,
        data_offsets: [u64; 2],
    }
    let mut raw: HashMap<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|e| format!("{name}: invalid safetensors header: {e}"))?;
    raw.remove("__metadata__");
    let mut shapes = BTreeMap::new();
    let mut end = 0;
    for (tensor, value) in raw {
        let info: Info =
            serde_json::from_value(value).map_err(|e| format!("{name}: tensor {tensor}: invalid header entry: {e}"))?;
        end = end.max(info.data_offsets[1]);
        shapes.insert(tensor, info.shape);
    }
    // Offsets are the file's word: a huge one must be refused, not overflow.
    let need = (8 + n).saturating_add(end);
    if need > len {
        return Err(format!("{name} is truncated: its header needs {need} bytes, the file has {len}"));
    }
    Ok(shapes)
}

/// `hub_name` (the manifest's layout) in the layout `prefixes` found in the checkpoint.
pub fn in_layout(hub_name: &str, prefixes: &TensorPrefixes) -> String {
    let hub = TensorPrefixes::hub();
    for (from, to) in
        [(&hub.vision, &prefixes.vision), (&hub.projector, &prefixes.projector), (&hub.text, &prefixes.text)]
    {
        if let Some(rest) = hub_name.strip_prefix(from.as_str()).and_then(|r| r.strip_prefix('.')) {
            return format!("{to}.{rest}");
        }
    }
    hub_name.to_string()
}

/// The pushed config against the serving one: the request shapes robots use, then the architecture.
pub fn check_compatible(serving: &CheckpointConfig, pushed: &CheckpointConfig) -> Result<(), String> {
    let mut problems = Vec::new();
    let (s, p) = (&serving.seeq, &pushed.seeq);
    if p.camera_names != s.camera_names {
        problems.push(format!("camera_names is {:?}, the serving model's is {:?}", p.camera_names, s.camera_names));
    }
    if p.action_dim != s.action_dim {
        problems.push(format!("action_dim is {}, the serving model's is {}", p.action_dim, s.action_dim));
    }
    if p.action_horizon != s.action_horizon {
        problems.push(format!("action_horizon is {}, the serving model's is {}", p.action_horizon, s.action_horizon));
    }
    let (pi, si) = (pushed.vision_config.image_size, serving.vision_config.image_size);
    if pi != si {
        problems.push(format!("vision_config.image_size is {pi}, the serving model's is {si}"));
    }
    if !problems.is_empty() {
        return Err(format!("config.json is incompatible with the serving model: {}", problems.join("; ")));
    }
    let want = expected_tensors(serving);
    let got: HashMap<String, Vec<usize>> = expected_tensors(pushed).into_iter().map(|t| (t.name, t.shape)).collect();
    for spec in &want {
        match got.get(&spec.name) {
            None => {
                return Err(format!(
                    "config.json describes another architecture than the serving model's: it has no tensor {}",
                    spec.name
                ))
            }
            Some(shape) if *shape != spec.shape => {
                return Err(format!(
                    "config.json describes another architecture than the serving model's: its tensor {} would have \
                     shape {shape:?}, the serving model's has {:?}",
                    spec.name, spec.shape
                ))
            }
            Some(_) => {}
        }
    }
    if got.len() != want.len() {
        let known: HashSet<&str> = want.iter().map(|t| t.name.as_str()).collect();
        let extra = got.keys().find(|n| !known.contains(n.as_str())).cloned().unwrap_or_default();
        return Err(format!(
            "config.json describes another architecture than the serving model's: it has {} tensors, the serving \
             model {} (e.g. {extra})",
            got.len(),
            want.len()
        ));
    }
    Ok(())
}

/// Every tensor of the serving model's manifest must be in the weight files with the same shape.
pub fn check_tensors(serving: &CheckpointConfig, files: &CheckpointFiles) -> Result<(), String> {
    let expected = expected_tensors(serving);
    // A generous allowance per tensor entry ({"dtype", "shape", "data_offsets"} and a long name), so that a
    // header inflated with junk entries is refused before it is parsed.
    let max_header_bytes = 64 * 1024 + 1024 * expected.len() as u64;
    let mut shapes = HashMap::new();
    let mut home: HashMap<String, String> = HashMap::new();
    for path in &files.weights {
        let file = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        for (name, shape) in safetensors_shapes(path, max_header_bytes)? {
            if let Some(other) = home.insert(name.clone(), file.clone()) {
                return Err(format!("tensor {name} is in both {other} and {file}"));
            }
            shapes.insert(name, shape);
        }
    }
    let prefixes = TensorPrefixes::detect(|n| shapes.contains_key(n))?;
    let mut problems = Vec::new();
    for spec in expected {
        let name = in_layout(&spec.name, &prefixes);
        match shapes.get(&name) {
            None => problems.push(format!("tensor {name} is missing")),
            Some(shape) if *shape != spec.shape => {
                problems.push(format!("tensor {name} has shape {shape:?}, the serving model needs {:?}", spec.shape))
            }
            Some(_) => {}
        }
    }
    match problems.len() {
        0 => Ok(()),
        1 => Err(problems.remove(0)),
        n => Err(format!(
            "{n} tensors do not match the serving model: {}{}",
            problems.iter().take(5).cloned().collect::<Vec<_>>().join("; "),
            if n > 5 { "; ..." } else { "" }
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_names_follow_the_checkpoint_layout() {
        let t5 = TensorPrefixes {
            vision: "model.vision_tower".into(),
            projector: "model.multi_modal_projector.linear".into(),
            text: "model.language_model".into(),
        };
        assert_eq!(
            in_layout("language_model.model.layers.0.mlp.up_proj.weight", &t5),
            "model.language_model.layers.0.mlp.up_proj.weight"
        );
        assert_eq!(
            in_layout("vision_tower.vision_model.post_layernorm.bias", &t5),
            "model.vision_tower.post_layernorm.bias"
        );
        assert_eq!(in_layout("multi_modal_projector.linear.weight", &t5), "model.multi_modal_projector.linear.weight");
        assert_eq!(in_layout("seeq.q_head.bias", &t5), "seeq.q_head.bias");
    }
}
