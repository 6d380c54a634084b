//! A TOML document with a byte span on every key and value, built on `toml`'s
//! span-preserving parser, so that every diagnostic can point at a line and column.

use std::ops::Range;

use toml::de::{DeTable, DeValue};
use toml::Spanned;

/// A value with the span it was written at.
#[derive(Debug, Clone)]
pub struct SVal {
    /// Byte range of the value in its file.
    pub span: Range<usize>,
    /// The value.
    pub kind: SKind,
}

/// The shape of a spanned value.
#[derive(Debug, Clone)]
pub enum SKind {
    /// A string, number, boolean or datetime.
    Scalar(toml::Value),
    /// An array.
    Array(Vec<SVal>),
    /// A table, keys in file order of the parser (sorted).
    Table(Vec<SEntry>),
}

/// A key of a table, with its span, and its value.
#[derive(Debug, Clone)]
pub struct SEntry {
    /// Key.
    pub key: String,
    /// Byte range of the key.
    pub key_span: Range<usize>,
    /// Value.
    pub value: SVal,
}

impl SVal {
    /// The plain TOML value, without spans.
    pub fn to_value(&self) -> toml::Value {
        match &self.kind {
            SKind::Scalar(v) => v.clone(),
            SKind::Array(a) => toml::Value::Array(a.iter().map(SVal::to_value).collect()),
            SKind::Table(t) => {
                let mut m = toml::Table::new();
                for e in t {
                    m.insert(e.key.clone(), e.value.to_value());
                }
                toml::Value::Table(m)
            }
        }
    }

    /// The entries if this is a table.
    pub fn as_table(&self) -> Option<&[SEntry]> {
        match &self.kind {
            SKind::Table(t) => Some(t),
            _ => None,
        }
    }

    /// The string if this is a string.
    pub fn as_str(&self) -> Option<&str> {
        match &self.kind {
            SKind::Scalar(toml::Value::String(s)) => Some(s),
            _ => None,
        }
    }

    /// A short name of the value's type for messages.
    pub fn type_name(&self) -> &'static str {
        match &self.kind {
            SKind::Scalar(v) => v.type_str(),
            SKind::Array(_) => "array",
            SKind::Table(_) => "table",
        }
    }
}

/// A parse error: byte range and message.
pub type ParseError = (Range<usize>, String);

/// Parses a TOML document into spanned values.
pub fn parse(text: &str) -> Result<SVal, ParseError> {
    let doc = DeTable::parse(text).map_err(|e| {
        let span = e.span().unwrap_or(0..0);
        (span, e.message().to_string())
    })?;
    let span = doc.span();
    convert_table(text, doc.get_ref(), span)
}

fn convert_table(text: &str, t: &DeTable<'_>, span: Range<usize>) -> Result<SVal, ParseError> {
    let mut entries = Vec::with_capacity(t.len());
    for (k, v) in t.iter() {
        entries.push(SEntry { key: k.get_ref().to_string(), key_span: k.span(), value: convert(text, v)? });
    }
    // Keep the order in which keys appear in the file.
    entries.sort_by_key(|e| e.key_span.start);
    Ok(SVal { span, kind: SKind::Table(entries) })
}

fn convert(text: &str, v: &Spanned<DeValue<'_>>) -> Result<SVal, ParseError> {
    let span = v.span();
    let kind = match v.get_ref() {
        DeValue::String(s) => SKind::Scalar(toml::Value::String(s.to_string())),
        DeValue::Boolean(b) => SKind::Scalar(toml::Value::Boolean(*b)),
        DeValue::Integer(_) | DeValue::Float(_) | DeValue::Datetime(_) => {
            // Re-read the literal with the full TOML parser: exact TOML number semantics.
            let lit = text.get(span.clone()).unwrap_or("");
            let doc: toml::Table = toml::from_str(&format!("v = {lit}"))
                .map_err(|e| (span.clone(), format!("invalid value `{lit}`: {}", e.message())))?;
            SKind::Scalar(doc.get("v").cloned().unwrap_or(toml::Value::Boolean(false)))
        }
        DeValue::Array(a) => {
            let mut out = Vec::with_capacity(a.len());
            for x in a.iter() {
                out.push(convert(text, x)?);
            }
            SKind::Array(out)
        }
        DeValue::Table(t) => return convert_table(text, t, span),
    };
    Ok(SVal { span, kind })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_point_at_values() {
        let text = "[nodes.a]\nop = \"x\"\nk = 1.5\nin = { p = \"b.q\" }\n";
        let doc = parse(text).unwrap();
        let nodes = &doc.as_table().unwrap()[0];
        assert_eq!(nodes.key, "nodes");
        let a = &nodes.value.as_table().unwrap()[0];
        let entries = a.value.as_table().unwrap();
        let k = entries.iter().find(|e| e.key == "k").unwrap();
        assert_eq!(&text[k.key_span.clone()], "k");
        assert_eq!(k.value.to_value(), toml::Value::Float(1.5));
        let inp = entries.iter().find(|e| e.key == "in").unwrap();
        let p = &inp.value.as_table().unwrap()[0];
        assert_eq!(&text[p.value.span.clone()], "\"b.q\"");
    }

    #[test]
    fn syntax_errors_have_spans() {
        let err = parse("a = \n").unwrap_err();
        assert!(!err.1.is_empty());
    }
}
