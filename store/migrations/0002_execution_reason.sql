-- Schema version 2: why each execution ran (the plan's dirty reasons, as text), so that the
-- registry alone explains a re-run.
ALTER TABLE executions ADD COLUMN reason TEXT;
