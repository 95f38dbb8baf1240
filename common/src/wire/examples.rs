//! The JSON examples of `docs/protocol.md`, for tests that need real messages.
//!
//! Each example follows a `<!-- golden: Name -->` line as a fenced `json` block. The
//! common tests check that each decodes and re-encodes to itself, so they are always
//! valid messages of the current schema.

/// `docs/protocol.md`, built in.
pub const PROTOCOL_MD: &str = include_str!("../../../docs/protocol.md");

/// Every example as (name, JSON), in document order.
pub fn all() -> Vec<(&'static str, &'static str)> {
    let mut examples = Vec::new();
    let mut rest = PROTOCOL_MD;
    while let Some(start) = rest.find("<!-- golden: ") {
        rest = &rest[start + "<!-- golden: ".len()..];
        let Some((name, after)) = rest.split_once(" -->") else {
            break;
        };
        let Some((_, body)) = after.split_once("```json\n") else {
            break;
        };
        let Some((json, after_block)) = body.split_once("\n```") else {
            break;
        };
        examples.push((name, json));
        rest = after_block;
    }
    examples
}

/// The example called `name`, decoded as a `T`: for tests and benches, so it panics,
/// naming the example, when there is none of that name or it is not a `T` (the
/// examples are built in: that is a bug in the caller, not bad input).
pub fn decoded<T: super::WireMessage>(name: &str) -> T {
    let json = get(name).unwrap_or_else(|| panic!("no example {name} in docs/protocol.md"));
    super::decode(json.as_bytes())
        .unwrap_or_else(|error| panic!("example {name} is not a {}: {error}", T::NAME))
}

/// The example called `name` (e.g. `TrackUpdate`, `Command:stop`).
pub fn get(name: &str) -> Option<&'static str> {
    all()
        .into_iter()
        .find(|(n, _)| *n == name)
        .map(|(_, json)| json)
}
