//! Class names from a model's `names` metadata.

/// Parses an Ultralytics `names` string, a Python dict literal like `{0: 'person', 1: "car"}`
/// (a JSON object or list also works), into `nc` names; ids missing from it get `class_<id>`.
pub fn parse_names(text: &str, nc: usize) -> Result<Vec<String>, String> {
    let mut names: Vec<String> = (0..nc).map(|i| format!("class_{i}")).collect();
    let text = text.trim();
    if let Ok(list) = serde_json::from_str::<Vec<String>>(text) {
        for (i, name) in list.into_iter().enumerate().take(nc) {
            names[i] = name;
        }
        return Ok(names);
    }
    let body = text
        .strip_prefix('{')
        .and_then(|t| t.strip_suffix('}'))
        .ok_or_else(|| format!("expected a dict like {{0: 'person'}}, got `{}`", preview(text)))?;
    let mut rest = body.trim();
    while !rest.is_empty() {
        let (key, after) = rest.split_once(':').ok_or_else(|| format!("missing `:` near `{}`", preview(rest)))?;
        let key = key.trim().trim_matches(|c| c == '"' || c == '\'');
        let id: usize = key.parse().map_err(|_| format!("class id `{key}` is not a number"))?;
        let after = after.trim_start();
        let quote = after.chars().next().filter(|c| *c == '\'' || *c == '"').ok_or_else(|| {
            format!("name of class {id} is not a quoted string near `{}`", preview(after))
        })?;
        let close = after[1..].find(quote).ok_or_else(|| format!("unterminated name of class {id}"))?;
        let name = &after[1..1 + close];
        if id < nc {
            names[id] = name.to_owned();
        }
        rest = after[close + 2..].trim_start().trim_start_matches(',').trim_start();
    }
    Ok(names)
}

fn preview(s: &str) -> String {
    s.chars().take(40).collect()
}

#[cfg(test)]
mod tests {
    use super::parse_names;

    #[test]
    fn python_dict_literal() {
        let names = parse_names("{0: 'person', 1: \"traffic light\", 3: 'a, b'}", 5).unwrap();
        assert_eq!(names, ["person", "traffic light", "class_2", "a, b", "class_4"]);
    }

    #[test]
    fn json_list() {
        assert_eq!(parse_names("[\"a\", \"b\"]", 2).unwrap(), ["a", "b"]);
    }

    #[test]
    fn malformed_is_an_error() {
        assert!(parse_names("{0 'person'}", 1).is_err());
        assert!(parse_names("person", 1).is_err());
        assert!(parse_names("{x: 'person'}", 1).is_err());
    }
}
