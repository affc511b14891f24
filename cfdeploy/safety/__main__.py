"""``python -m cfdeploy.safety``: print the blocks docs/safety.md copies (diagram, transition table, limits, the dead-man envelope)."""

from cfdeploy.safety.docs import envelope_table_markdown, limits_table_markdown, state_diagram_mermaid, transition_table_markdown

print(state_diagram_mermaid(), transition_table_markdown(), limits_table_markdown(), envelope_table_markdown(), sep="\n\n")
