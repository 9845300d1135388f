//! One description of a message's fields that both writes its JSON and makes its JSON
//! schema ([`Fields`]): each topic's fields are listed once (`topics.rs`), and the schema a
//! channel declares is made from the very calls that write its messages, so the two cannot
//! disagree.
//!
//! Keys carry their unit as the config's keys do (`q0_rad`, `compute_us`, `t0_ns`); the
//! schema's `description` says what the value is, with its unit in brackets. A vector of
//! joints is one key per joint, `<symbol><i>_<unit>` for `i` in `0..n`: the message's own
//! joint count, so any `n` is written as it is.

use std::fmt::{self, Write as _};

use serde_json::{json, Map, Value};

/// What a topic's field list is written to: a message ([`JsonFields`]) or a schema
/// ([`SchemaFields`]).
pub trait Fields {
    /// An integer (`null` for `None`).
    fn int(&mut self, key: &str, desc: &str, v: Option<i64>);
    /// A number; NaN and infinities are written as `null` (JSON has none); `None` leaves the
    /// key out of this message.
    fn num(&mut self, key: &str, desc: &str, v: Option<f64>);
    /// A name (an enum's variant).
    fn name(&mut self, key: &str, desc: &str, v: &dyn fmt::Debug);
    /// One number per joint: keys `<sym><i>_<unit>`; `None` leaves them out of this message.
    fn joints(&mut self, sym: &str, unit: &str, desc: &str, v: Option<&[f64]>);
    /// True for a schema (which declares every key a message of its kind may have).
    fn declares(&self) -> bool {
        false
    }
}

/// Writes one message's JSON object into a reused buffer (no allocation per message once the
/// buffer has grown).
#[derive(Debug, Default)]
pub struct JsonFields {
    buf: String,
    first: bool,
}

impl JsonFields {
    /// Starts a new object (clears the buffer).
    pub fn begin(&mut self) {
        self.buf.clear();
        self.buf.push('{');
        self.first = true;
    }

    /// Closes the object; its bytes.
    pub fn finish(&mut self) -> &[u8] {
        self.buf.push('}');
        self.buf.as_bytes()
    }

    /// `"key":` (keys are the exporter's own identifiers: no escaping needed); a joint's key
    /// is `prefix`, its index, `_`, `unit`.
    fn key(&mut self, prefix: &str, joint: Option<usize>, unit: &str) {
        if !self.first {
            self.buf.push(',');
        }
        self.first = false;
        self.buf.push('"');
        self.buf.push_str(prefix);
        if let Some(i) = joint {
            self.buf.push_str(itoa::Buffer::new().format(i));
            self.buf.push('_');
            self.buf.push_str(unit);
        }
        self.buf.push_str("\":");
    }

    fn number(&mut self, v: f64) {
        if v.is_finite() {
            // The shortest repr that reads back to the same f64 (`1e-7`, `0.25`): zmij's,
            // serde_json's own (three quarters of ryu's time here, `perf` in docs/export.md).
            self.buf.push_str(zmij::Buffer::new().format_finite(v));
        } else {
            self.buf.push_str("null");
        }
    }
}

impl Fields for JsonFields {
    fn int(&mut self, key: &str, _desc: &str, v: Option<i64>) {
        self.key(key, None, "");
        match v {
            Some(v) => self.buf.push_str(itoa::Buffer::new().format(v)),
            None => self.buf.push_str("null"),
        }
    }

    fn num(&mut self, key: &str, _desc: &str, v: Option<f64>) {
        if let Some(v) = v {
            self.key(key, None, "");
            self.number(v);
        }
    }

    fn name(&mut self, key: &str, _desc: &str, v: &dyn fmt::Debug) {
        self.key(key, None, "");
        let _ = write!(self.buf, "\"{v:?}\"");
    }

    fn joints(&mut self, sym: &str, unit: &str, _desc: &str, v: Option<&[f64]>) {
        for (i, &x) in v.into_iter().flatten().enumerate() {
            self.key(sym, Some(i), unit);
            self.number(x);
        }
    }
}

/// Collects a JSON schema's `properties` from a field list run over a sample message (its
/// joint count is the channel's).
#[derive(Debug, Default)]
pub struct SchemaFields {
    props: Map<String, Value>,
    required: Vec<String>,
}

impl SchemaFields {
    /// The schema (draft 2020-12, as Foxglove reads it) titled `title`.
    pub fn schema(self, title: &str, description: &str) -> Value {
        json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "description": description,
            "type": "object",
            "properties": self.props,
            "required": self.required,
        })
    }

    fn put(&mut self, key: String, kind: Value, desc: String, required: bool) {
        if required {
            self.required.push(key.clone());
        }
        self.props
            .insert(key, json!({"type": kind, "description": desc}));
    }
}

impl Fields for SchemaFields {
    fn declares(&self) -> bool {
        true
    }

    fn int(&mut self, key: &str, desc: &str, _v: Option<i64>) {
        self.put(key.into(), json!(["integer", "null"]), desc.into(), true);
    }

    fn num(&mut self, key: &str, desc: &str, _v: Option<f64>) {
        // Present unless the message says otherwise (`None` leaves it out): not required.
        self.put(key.into(), json!(["number", "null"]), desc.into(), false);
    }

    fn name(&mut self, key: &str, desc: &str, _v: &dyn fmt::Debug) {
        self.put(key.into(), json!("string"), desc.into(), true);
    }

    fn joints(&mut self, sym: &str, unit: &str, desc: &str, v: Option<&[f64]>) {
        for i in 0..v.map_or(0, <[f64]>::len) {
            self.put(
                format!("{sym}{i}_{unit}"),
                json!(["number", "null"]),
                format!("{desc}, joint {i}"),
                false,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fields(s: &mut dyn Fields, q: &[f64]) {
        s.int("seq", "tick k", Some(3));
        s.num("t_s", "time [s]", Some(0.25));
        s.num("gone_us", "absent [us]", None);
        s.num("nan_us", "not a number [us]", Some(f64::NAN));
        s.name("state", "a state", &nmpc_msgs::PlantState::Safe);
        s.joints("q", "rad", "angle [rad]", Some(q));
    }

    #[test]
    fn a_message_is_json_whose_keys_its_schema_declares() {
        let q = [1.5, -2e-9, 3.0];
        let mut j = JsonFields::default();
        j.begin();
        fields(&mut j, &q);
        let msg: Value = serde_json::from_slice(j.finish()).unwrap();
        assert_eq!(
            msg,
            json!({"seq": 3, "t_s": 0.25, "nan_us": null, "state": "Safe",
                   "q0_rad": 1.5, "q1_rad": -2e-9, "q2_rad": 3.0})
        );
        let mut s = SchemaFields::default();
        fields(&mut s, &q);
        let schema = s.schema("t", "d");
        let props = schema["properties"].as_object().unwrap();
        for k in msg.as_object().unwrap().keys() {
            assert!(props.contains_key(k), "{k} not in the schema");
        }
        assert_eq!(props["q2_rad"]["description"], "angle [rad], joint 2");
        assert!(props.contains_key("gone_us"));
        assert_eq!(schema["required"], json!(["seq", "state"]));
    }

    #[test]
    fn the_buffer_is_reused_message_after_message() {
        let mut j = JsonFields::default();
        for v in [1.0, 2.0] {
            j.begin();
            j.num("x", "", Some(v));
            let m: Value = serde_json::from_slice(j.finish()).unwrap();
            assert_eq!(m, json!({"x": v}));
        }
    }
}
