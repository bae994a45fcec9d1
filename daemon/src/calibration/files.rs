//! Reading calibration files into named nodes: OpenCV `FileStorage` YAML and XML, and plain
//! YAML (ROS camera_info). Only the shapes calibrations use are kept: matrices
//! (`rows`, `cols`, `data`), numbers, strings, and sequences of numbers.

use std::collections::BTreeMap;

use yaml_rust2::Yaml;

/// One named value of a calibration file.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    Matrix {
        rows: usize,
        cols: usize,
        data: Vec<f64>,
    },
    Number(f64),
    Text(String),
    Numbers(Vec<f64>),
    /// Anything else (a nested map, a sequence of strings): present, but not a value a
    /// calibration field can be read from.
    Other(&'static str),
}

impl Node {
    pub fn describe(&self) -> String {
        match self {
            Self::Matrix { rows, cols, .. } => format!("a {rows}x{cols} matrix"),
            Self::Number(v) => format!("the number {v}"),
            Self::Text(t) => format!("the text {t:?}"),
            Self::Numbers(v) => format!("a sequence of {} numbers", v.len()),
            Self::Other(what) => (*what).to_owned(),
        }
    }
}

pub type Nodes = BTreeMap<String, Node>;

fn yaml_number(y: &Yaml) -> Option<f64> {
    match y {
        Yaml::Real(_) => y.as_f64(),
        Yaml::Integer(i) => Some(*i as f64),
        // OpenCV writes non-finite values as .Nan / .Inf, which YAML reads as reals; a quoted
        // number stays text and is not a number.
        _ => None,
    }
}

fn yaml_node(y: &Yaml) -> Node {
    match y {
        Yaml::Real(_) | Yaml::Integer(_) => {
            yaml_number(y).map_or(Node::Other("a number"), Node::Number)
        }
        Yaml::String(s) => Node::Text(s.clone()),
        Yaml::Boolean(b) => Node::Text(b.to_string()),
        Yaml::Array(items) => match items.iter().map(yaml_number).collect::<Option<Vec<_>>>() {
            Some(v) => Node::Numbers(v),
            None => Node::Other("a sequence that is not all numbers"),
        },
        Yaml::Hash(h) => {
            let get = |k: &str| h.get(&Yaml::String(k.to_owned()));
            let (Some(rows), Some(cols), Some(data)) = (get("rows"), get("cols"), get("data"))
            else {
                return Node::Other("a map without rows, cols and data");
            };
            let (Some(rows), Some(cols)) = (rows.as_i64(), cols.as_i64()) else {
                return Node::Other("a matrix whose rows or cols is not an integer");
            };
            let Some(data) = data
                .as_vec()
                .and_then(|d| d.iter().map(yaml_number).collect::<Option<Vec<_>>>())
            else {
                return Node::Other("a matrix whose data is not a sequence of numbers");
            };
            match (usize::try_from(rows), usize::try_from(cols)) {
                (Ok(rows), Ok(cols)) => Node::Matrix { rows, cols, data },
                _ => Node::Other("a matrix with a negative size"),
            }
        }
        Yaml::Null => Node::Other("an empty value"),
        _ => Node::Other("a value of an unknown kind"),
    }
}

/// A YAML document (OpenCV's `%YAML:1.0` header line included) as nodes.
pub fn parse_yaml(text: &str) -> Result<Nodes, String> {
    // OpenCV 3/4 write "%YAML:1.0", which is not a YAML directive; drop directive lines.
    let body: String = text
        .lines()
        .filter(|l| !l.starts_with("%YAML"))
        .map(|l| format!("{l}\n"))
        .collect();
    let docs = yaml_rust2::YamlLoader::load_from_str(&body).map_err(|e| e.to_string())?;
    let Some(Yaml::Hash(top)) = docs.into_iter().next() else {
        return Err("the document is not a map of named values".to_owned());
    };
    let mut nodes = Nodes::new();
    for (k, v) in &top {
        let key = match k {
            Yaml::String(s) => s.clone(),
            other => format!("{other:?}"),
        };
        nodes.insert(key, yaml_node(v));
    }
    Ok(nodes)
}

fn xml_numbers(text: &str) -> Option<Vec<f64>> {
    text.split_whitespace().map(|t| t.parse().ok()).collect()
}

/// An OpenCV `FileStorage` XML document (`<opencv_storage>`) as nodes.
pub fn parse_xml(text: &str) -> Result<Nodes, String> {
    let doc = roxmltree::Document::parse(text).map_err(|e| e.to_string())?;
    let root = doc.root_element();
    if root.tag_name().name() != "opencv_storage" {
        return Err(format!(
            "the root element is <{}>, not <opencv_storage>",
            root.tag_name().name()
        ));
    }
    let mut nodes = Nodes::new();
    for el in root.children().filter(|n| n.is_element()) {
        let name = el.tag_name().name().to_owned();
        let child = |n: &str| {
            el.children()
                .find(|c| c.is_element() && c.tag_name().name() == n)
                .map(|c| c.text().unwrap_or("").trim().to_owned())
        };
        let node = if el.attribute("type_id") == Some("opencv-matrix") {
            match (child("rows"), child("cols"), child("data")) {
                (Some(r), Some(c), Some(d)) => match (r.parse(), c.parse(), xml_numbers(&d)) {
                    (Ok(rows), Ok(cols), Some(data)) => Node::Matrix { rows, cols, data },
                    _ => Node::Other("a matrix whose rows, cols or data are not numbers"),
                },
                _ => Node::Other("a matrix without rows, cols and data"),
            }
        } else if el.children().any(|c| c.is_element()) {
            Node::Other("a nested element")
        } else {
            let text = el.text().unwrap_or("").trim();
            match xml_numbers(text) {
                Some(v) if v.len() == 1 => Node::Number(v[0]),
                Some(v) if !v.is_empty() => Node::Numbers(v),
                _ => Node::Text(text.trim_matches('"').to_owned()),
            }
        };
        nodes.insert(name, node);
    }
    Ok(nodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opencv_yaml_of_both_generations_and_xml_read_the_same() {
        let yaml4 = "%YAML:1.0\n---\nM1: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [ 1., 2, 3.5e0,\n       -4. ]\nsize: [ 640, 480 ]\nmodel: equidistant\n";
        let yaml5 = yaml4.replace("%YAML:1.0", "%YAML 1.2");
        let xml = "<?xml version=\"1.0\"?>\n<opencv_storage>\n<M1 type_id=\"opencv-matrix\">\n  <rows>2</rows>\n  <cols>2</cols>\n  <dt>d</dt>\n  <data>\n    1. 2 3.5e0\n -4.</data></M1>\n<size>\n  640 480</size>\n<model>\"equidistant\"</model>\n</opencv_storage>\n";
        let want = Nodes::from([
            (
                "M1".to_owned(),
                Node::Matrix {
                    rows: 2,
                    cols: 2,
                    data: vec![1.0, 2.0, 3.5, -4.0],
                },
            ),
            ("size".to_owned(), Node::Numbers(vec![640.0, 480.0])),
            ("model".to_owned(), Node::Text("equidistant".to_owned())),
        ]);
        assert_eq!(parse_yaml(yaml4).unwrap(), want);
        assert_eq!(parse_yaml(&yaml5).unwrap(), want);
        assert_eq!(parse_xml(xml).unwrap(), want);
    }

    #[test]
    fn broken_documents_say_why() {
        assert!(parse_yaml("M1: [1, 2\n").is_err());
        assert!(parse_yaml("- 1\n- 2\n").unwrap_err().contains("not a map"));
        assert!(
            parse_xml("<root><a>1</a></root>")
                .unwrap_err()
                .contains("<root>")
        );
        assert!(parse_xml("<opencv_storage><a>1</opencv_storage>").is_err());
        let nodes = parse_yaml("M1:\n  rows: 3\n  cols: x\n  data: [1]\n").unwrap();
        assert!(matches!(nodes["M1"], Node::Other(_)), "{:?}", nodes["M1"]);
    }
}
