//! Typed reads from JSON configs (golden `config.json`, Hugging Face `config.json`) whose errors
//! name the field by its dotted path.

use serde_json::Value;

/// A config field that is missing or holds the wrong kind of value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("config field `{path}`: {reason}")]
pub struct JsonError {
    /// Dotted path from the document root, e.g. `text_config.hidden_size`.
    pub path: String,
    pub reason: String,
}

/// A JSON value together with its dotted path from the document root.
#[derive(Clone, Debug)]
pub struct Json<'a> {
    value: &'a Value,
    path: String,
}

impl<'a> Json<'a> {
    /// The document root.
    pub fn root(value: &'a Value) -> Self {
        Json { value, path: String::new() }
    }

    /// A value found at `path` by other means (e.g. an optional section).
    pub fn at(value: &'a Value, path: &str) -> Self {
        Json { value, path: path.to_string() }
    }

    /// The raw value.
    pub fn value(&self) -> &'a Value {
        self.value
    }

    /// The dotted path of this value.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The child `key`; missing is an error naming its path.
    pub fn field(&self, key: &str) -> Result<Json<'a>, JsonError> {
        let path = if self.path.is_empty() { key.to_string() } else { format!("{}.{key}", self.path) };
        match self.value.get(key) {
            Some(value) => Ok(Json { value, path }),
            None => Err(JsonError { path, reason: "missing".into() }),
        }
    }

    /// The child `key` if present.
    pub fn optional(&self, key: &str) -> Option<Json<'a>> {
        self.field(key).ok()
    }

    /// The descendant at the dotted `path` (`a.b` = `field("a")?.field("b")`); missing is an
    /// error naming the first absent key's path.
    pub fn nested(&self, path: &str) -> Result<Json<'a>, JsonError> {
        path.split('.').try_fold(self.clone(), |j, key| j.field(key))
    }

    /// The elements of a list, element i at the path `…[i]`.
    pub fn items(&self) -> Result<Vec<Json<'a>>, JsonError> {
        let list = self.value.as_array().ok_or_else(|| self.invalid("a list"))?;
        Ok(list.iter().enumerate().map(|(i, value)| Json { value, path: format!("{}[{i}]", self.path) }).collect())
    }

    /// The entries of an object, each at its dotted path.
    pub fn entries(&self) -> Result<Vec<(&'a str, Json<'a>)>, JsonError> {
        let map = self.value.as_object().ok_or_else(|| self.invalid("an object"))?;
        map.keys().map(|k| Ok((k.as_str(), self.field(k)?))).collect()
    }

    /// An error at this value: `expected …, found <value>`.
    pub fn invalid(&self, expected: &str) -> JsonError {
        JsonError { path: self.path.clone(), reason: format!("expected {expected}, found {}", self.value) }
    }

    pub fn usize(&self) -> Result<usize, JsonError> {
        self.value.as_u64().and_then(|v| usize::try_from(v).ok()).ok_or_else(|| self.invalid("a non-negative integer"))
    }

    pub fn u32(&self) -> Result<u32, JsonError> {
        self.value.as_u64().and_then(|v| u32::try_from(v).ok()).ok_or_else(|| self.invalid("an integer in u32"))
    }

    pub fn f64(&self) -> Result<f64, JsonError> {
        self.value.as_f64().ok_or_else(|| self.invalid("a number"))
    }

    pub fn bool(&self) -> Result<bool, JsonError> {
        self.value.as_bool().ok_or_else(|| self.invalid("true or false"))
    }

    pub fn str(&self) -> Result<&'a str, JsonError> {
        self.value.as_str().ok_or_else(|| self.invalid("a string"))
    }

    pub fn usize_list(&self) -> Result<Vec<usize>, JsonError> {
        let expected = "a list of non-negative integers";
        let list = self.value.as_array().ok_or_else(|| self.invalid(expected))?;
        list.iter().map(|v| v.as_u64().map(|v| v as usize).ok_or_else(|| self.invalid(expected))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn reads_and_names_the_bad_field() {
        let doc = json!({ "text_config": { "hidden_size": 64, "theta": 1e4, "qk_norm": true, "ids": [1, 2] } });
        let t = Json::root(&doc).field("text_config").unwrap();
        assert_eq!(t.field("hidden_size").unwrap().usize(), Ok(64));
        assert_eq!(t.field("theta").unwrap().f64(), Ok(1e4));
        assert_eq!(t.field("qk_norm").unwrap().bool(), Ok(true));
        assert_eq!(t.field("ids").unwrap().usize_list(), Ok(vec![1, 2]));
        let missing = t.field("num_heads").unwrap_err();
        assert_eq!(missing, JsonError { path: "text_config.num_heads".into(), reason: "missing".into() });
        let wrong = t.field("theta").unwrap().usize().unwrap_err();
        assert_eq!(wrong.path, "text_config.theta");
        assert_eq!(
            wrong.to_string(),
            "config field `text_config.theta`: expected a non-negative integer, found 10000.0"
        );
        assert!(t.optional("absent").is_none());
        // dotted paths, list elements and object entries carry their own paths
        let root = Json::root(&doc);
        assert_eq!(root.nested("text_config.ids").unwrap().path(), "text_config.ids");
        assert_eq!(root.nested("text_config.vision.depth").unwrap_err().path, "text_config.vision");
        let ids = root.nested("text_config.ids").unwrap().items().unwrap();
        assert_eq!((ids[1].path(), ids[1].usize()), ("text_config.ids[1]", Ok(2)));
        let bad = root.nested("text_config.theta").unwrap().items().unwrap_err();
        assert_eq!(bad.to_string(), "config field `text_config.theta`: expected a list, found 10000.0");
        let keys: Vec<_> = t.entries().unwrap().into_iter().map(|(k, j)| (k, j.path().to_string())).collect();
        assert_eq!(keys[0], ("hidden_size", "text_config.hidden_size".to_string()));
        assert_eq!(keys.len(), 4);
    }
}
