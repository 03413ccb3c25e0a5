//! The top-level keys of a settings struct, read from its `Deserialize` impl: the names serde
//! accepts, so unknown-key errors can list them and `--help` can match flags to them.

use serde::de::{self, Deserializer, Visitor};

/// The field names `S` deserializes (its `#[serde(rename)]`d names, in declaration order). Empty for
/// a type that is not a plain struct (a map, or a struct with `#[serde(flatten)]`): then unknown keys
/// are left to serde's own `deny_unknown_fields` error.
pub fn keys<S: de::DeserializeOwned>() -> Vec<&'static str> {
    let mut fields = None;
    // The probe always errs: it only records what the derived impl asks for.
    let _ = S::deserialize(Probe(&mut fields));
    fields.map(<[&str]>::to_vec).unwrap_or_default()
}

/// A deserializer that records the field list of `deserialize_struct` and fails every request.
struct Probe<'a>(&'a mut Option<&'static [&'static str]>);

/// The probe's only error.
#[derive(Debug)]
struct Probed;

impl std::fmt::Display for Probed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("field-name probe")
    }
}

impl std::error::Error for Probed {}

impl de::Error for Probed {
    fn custom<T: std::fmt::Display>(_: T) -> Self {
        Probed
    }
}

impl<'de> Deserializer<'de> for Probe<'_> {
    type Error = Probed;

    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Probed> {
        Err(Probed)
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, Probed> {
        *self.0 = Some(fields);
        Err(Probed)
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option
        unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct S {
        a: u32,
        #[serde(rename = "bee")]
        b: Option<String>,
    }

    #[test]
    fn keys_are_the_serde_names_in_order() {
        assert_eq!(keys::<S>(), ["a", "bee"]);
        assert!(keys::<std::collections::BTreeMap<String, u32>>().is_empty());
    }
}
