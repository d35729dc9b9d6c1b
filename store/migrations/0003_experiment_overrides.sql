-- xslider registry, schema version 3: the command-line overrides (`--set PATH=VALUE`) of an
-- experiment's latest plan, as a JSON list of strings in the order given.
ALTER TABLE experiments ADD COLUMN overrides_json TEXT NOT NULL DEFAULT '[]';
