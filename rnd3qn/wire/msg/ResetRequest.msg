# Reset every world of a sim: the query payload on <ns>/sim/<id>/reset.

int64 seed           # reseed the sim's random streams with this seed; -1 keeps the current streams
