//! Strict JSON for every file ftact reads (config.json, ftact.json, safetensors headers, the
//! shard index, tokenizer files): RFC 8259 as `serde_json` parses it, plus one rule the RFC
//! leaves open — a name repeated inside one object is refused. A repeated name makes an object
//! ambiguous (serde_json keeps the last value, other readers the first), so a file that two
//! tools would read differently is an error rather than a silent choice.
//!
//! Nesting is bounded by serde_json's recursion limit (128 levels), so deep input is an error,
//! not a stack overflow.

use std::fmt;
use std::sync::Arc;

use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Value};

use crate::error::{Shared, StoreError};

/// Parses `text` into a [`Value`], refusing duplicate object keys at any depth. The error
/// ([`StoreError::Json`], the parser's error as its source) names the key and serde_json's line
/// and column.
pub fn parse_str(text: &str) -> Result<Value, StoreError> {
    parse_strict(serde_json::Deserializer::from_str(text)).map_err(json_error)
}

/// [`parse_str`] on bytes (which must be UTF-8, as RFC 8259 requires).
pub fn parse_slice(bytes: &[u8]) -> Result<Value, StoreError> {
    parse_slice_raw(bytes).map_err(json_error)
}

/// [`parse_slice`] with the parser's own error, for readers that make it the source of an error
/// naming their file.
pub(crate) fn parse_slice_raw(bytes: &[u8]) -> Result<Value, serde_json::Error> {
    parse_strict(serde_json::Deserializer::from_slice(bytes))
}

fn parse_strict<'de, R: serde_json::de::Read<'de>>(mut de: serde_json::Deserializer<R>) -> Result<Value, serde_json::Error> {
    let v = StrictValue::deserialize(&mut de)?;
    de.end()?;
    Ok(v.0)
}

fn json_error(e: serde_json::Error) -> StoreError {
    StoreError::Json { source: Shared(Arc::new(e)) }
}

struct StrictValue(Value);

impl<'de> Deserialize<'de> for StrictValue {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(StrictVisitor).map(StrictValue)
    }
}

struct StrictVisitor;

impl<'de> Visitor<'de> for StrictVisitor {
    type Value = Value;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
        // serde_json only produces finite floats; `from_f64` is None otherwise
        Ok(serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number))
    }
    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_owned()))
    }
    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }
    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_none<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut out = Vec::new();
        while let Some(StrictValue(v)) = seq.next_element()? {
            out.push(v);
        }
        Ok(Value::Array(out))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut out = Map::new();
        while let Some(k) = map.next_key::<String>()? {
            if out.contains_key(&k) {
                return Err(de::Error::custom(format_args!("duplicate key `{k}` in one object (a repeated name is ambiguous; each key may appear once)")));
            }
            let StrictValue(v) = map.next_value()?;
            out.insert(k, v);
        }
        Ok(Value::Object(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duplicates_refused_at_any_depth() {
        for text in [
            r#"{"a": 1, "a": 1}"#,
            r#"{"a": 1, "b": 2, "a": 3}"#,
            r#"{"x": {"y": [1, {"k": 0, "k": 1}]}}"#,
            r#"[{"n": null, "n": null}]"#,
            "{\"\\u0061\": 1, \"a\": 2}",
        ] {
            let e = parse_str(text).unwrap_err().to_string();
            assert!(e.contains("duplicate key"), "{text}: {e}");
            assert!(parse_slice(text.as_bytes()).is_err());
        }
    }

    #[test]
    fn same_values_as_serde_json() {
        let text = r#"{"a": [1, -2, 3.5, 1e300, true, null, "s"], "b": {"c": {}}, "big": 18446744073709551615}"#;
        assert_eq!(parse_str(text).unwrap(), serde_json::from_str::<Value>(text).unwrap());
    }

    #[test]
    fn deep_nesting_is_an_error_not_a_stack_overflow() {
        let deep = "[".repeat(200_000);
        assert!(parse_str(&deep).is_err());
        let deep = "{\"a\":".repeat(100_000);
        assert!(parse_str(&deep).is_err());
    }

    #[test]
    fn trailing_data_refused() {
        assert!(parse_str("{} {}").is_err());
        assert!(parse_str("{}").is_ok());
    }
}
