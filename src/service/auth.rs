//! Authorization on token strings: each transport extracts the presented token (HTTP's `Authorization: Bearer`,
//! gRPC's metadata) and asks for a scope here.

use super::Service;
use crate::Error;

/// What a request wants to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Queries and reads (localize, scene list and details, the status data): the query token when one is set,
    /// else open.
    Query,
    /// Scene management: the admin token; with none configured, management is refused.
    Admin,
    /// `/metrics`: the metrics token when one is set, else the query token's rule (scene ids are in its labels,
    /// and they are no more public there than in the scene list).
    Metrics,
}

/// The token of an `Authorization` value `Bearer <token>` (HTTP's header, gRPC's metadata entry): the scheme is
/// case-insensitive (RFC 9110 section 11.1), the token is not.
pub fn bearer_token(authorization: &str) -> Option<&str> {
    let (scheme, token) = authorization.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim_start_matches(' '))
}

/// Constant-time comparison, so that response timing does not reveal how much of a token matched.
fn tokens_equal(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn require(presented: Option<&str>, expected: &str) -> Result<(), Error> {
    match presented {
        Some(given) if tokens_equal(given, expected) => Ok(()),
        _ => Err(Error::Unauthorized),
    }
}

impl Service {
    /// Allows `scope` to a request presenting `token`, or says why not (`unauthorized`, `management_disabled`).
    pub fn authorize(&self, scope: Scope, token: Option<&str>) -> Result<(), Error> {
        let config = &self.config;
        match (scope, config.metrics_token.as_deref()) {
            (Scope::Admin, _) => {
                require(token, config.admin_token.as_deref().ok_or(Error::ManagementDisabled)?)
            }
            (Scope::Metrics, Some(expected)) => require(token, expected),
            (Scope::Query | Scope::Metrics, _) => {
                config.query_token.as_deref().map_or(Ok(()), |expected| require(token, expected))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_whole() {
        assert!(tokens_equal("abc", "abc"));
        assert!(!tokens_equal("abc", "abd"));
        assert!(!tokens_equal("abc", "abcd"));
        assert!(!tokens_equal("", "a"));
    }
}
